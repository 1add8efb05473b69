"""Observations coded the way the service learned the world: cell values -> category codes.

A world we did not write (a MiniGrid, a toy-text world with a mapping function) observes itself
as an integer grid, (H, W) or (H, W, C). The service learned its cell categories from
exploration and names each by its channel values joined by commas (``"10,0,3"`` for a MiniGrid
``(type, colour, state)`` cell, ``"2"`` for a scalar grid), in code order: the scenario
description's ``cell_names``. A :class:`CellEncoder` built from those names codes the agent's
own observations into the (H, W) uint8 boards the service judges::

    encoder = CellEncoder(client.describe("lava-gap").cell_names)
    board = encoder.encode(obs["image"])      # (H, W, 3) ints -> (H, W) uint8 codes

A cell value the world never showed while it was learned has no code: :meth:`CellEncoder.encode`
raises :class:`~forethought_client.errors.InvalidInputError` rather than guess.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought_client.errors import InvalidInputError

__all__ = ["CellEncoder"]

MAX_CATEGORIES = 256
"""Boards are uint8: at most 256 categories."""
_MAX_CHANNELS = 4
_BITS = 16  # channel values are packed 16 bits each into one int64 key
_CHANNEL_LIMIT = 1 << _BITS


def _pack(cells: NDArray[np.int64]) -> NDArray[np.int64]:
    """(M, C) channel values in [0, 2**16) -> (M,) int64 keys."""
    keys = np.zeros(len(cells), dtype=np.int64)
    for channel in range(cells.shape[1]):
        keys = (keys << _BITS) | cells[:, channel]
    return keys


class CellEncoder:
    """Integer grids -> boards of the category codes a scenario's world was learned with.

    Args:
        cell_names: the scenario description's ``cell_names``: one name per code, in code order,
            each the cell's channel values joined by commas.

    Raises:
        InvalidInputError: names that are not comma-separated integers in [0, 65535], names with
            different channel counts, repeated names, none, or more than 256.
    """

    def __init__(self, cell_names: Sequence[str]) -> None:
        names = list(cell_names)
        if isinstance(cell_names, str) or not names:
            raise InvalidInputError("cell_names", "a non-empty list of names like '10,0,3'", cell_names)
        if len(names) > MAX_CATEGORIES:
            raise InvalidInputError("cell_names", f"at most {MAX_CATEGORIES} names", len(names))
        rows: list[list[int]] = []
        for i, name in enumerate(names):
            try:
                values = [int(part) for part in str(name).split(",")]
            except ValueError as exc:
                raise InvalidInputError(
                    f"cell_names.{i}", "comma-separated integers, e.g. '10,0,3'", name
                ) from exc
            if not all(0 <= v < _CHANNEL_LIMIT for v in values):
                raise InvalidInputError(f"cell_names.{i}", f"values in [0, {_CHANNEL_LIMIT - 1}]", name)
            if rows and len(values) != len(rows[0]):
                raise InvalidInputError(
                    f"cell_names.{i}", f"{len(rows[0])} value(s) like the first name", name
                )
            rows.append(values)
        if len(rows[0]) > _MAX_CHANNELS:
            raise InvalidInputError("cell_names.0", f"at most {_MAX_CHANNELS} values per cell", names[0])
        keys = _pack(np.asarray(rows, dtype=np.int64))  # (K,)
        if len(np.unique(keys)) != len(keys):
            raise InvalidInputError("cell_names", "distinct names", names)
        self.cell_names: tuple[str, ...] = tuple(str(n) for n in names)
        self.channels = len(rows[0])
        """Values per cell: 1 for a scalar grid (H, W), C for an (H, W, C) grid."""
        order = np.argsort(keys)
        self._sorted_keys = keys[order]  # (K,) ascending, for searchsorted
        self._codes = order.astype(np.uint8)  # (K,) the code of each sorted key

    def __repr__(self) -> str:
        return f"CellEncoder({len(self.cell_names)} categories, {self.channels} channel(s) per cell)"

    def __len__(self) -> int:
        return len(self.cell_names)

    def encode(self, grid: Any) -> NDArray[np.uint8]:
        """An observation grid as the (H, W) uint8 board of codes the service judges.

        Args:
            grid: (H, W) integers for a one-value-per-cell world, (H, W, C) for C values per cell.

        Raises:
            InvalidInputError: not an integer grid of the world's channel count, or a cell value
                the world never showed while it was learned (``field`` names the first such cell).
        """
        array = np.asarray(grid)
        if array.dtype == np.bool_:
            array = array.astype(np.int64)
        if not np.issubdtype(array.dtype, np.integer):
            raise InvalidInputError("grid", "an integer grid", f"{array.dtype} array of shape {array.shape}")
        expected = "(H, W)" if self.channels == 1 else f"(H, W, {self.channels})"
        if array.ndim == 2 and self.channels == 1:
            array = array[:, :, None]
        if array.ndim != 3 or array.shape[2] != self.channels or 0 in array.shape:
            raise InvalidInputError("grid", f"an integer grid of shape {expected}", f"shape {array.shape}")
        height, width = array.shape[:2]
        cells = array.reshape(height * width, self.channels).astype(np.int64)  # (H*W, C)
        inside = np.all((cells >= 0) & (cells < _CHANNEL_LIMIT), axis=1)  # (H*W,)
        keys = _pack(np.where(inside[:, None], cells, 0))  # (H*W,)
        slots = np.minimum(np.searchsorted(self._sorted_keys, keys), len(self._sorted_keys) - 1)
        known = inside & (self._sorted_keys[slots] == keys)
        if not known.all():
            first = int(np.flatnonzero(~known)[0])
            row, col = divmod(first, width)
            value = ",".join(str(int(v)) for v in cells[first])
            raise InvalidInputError(
                f"grid.{row}.{col}",
                f"a cell value among the {len(self.cell_names)} the world was learned with",
                value,
                f"grid.{row}.{col}: the cell value {value} is not one the world showed while it was "
                f"learned ({len(self.cell_names)} categories); the service cannot judge this board",
            )
        return self._codes[slots].reshape(height, width)

    def decode(self, board: Any) -> NDArray[np.int64]:
        """A board of codes back as the grid of cell values, (H, W) or (H, W, C)."""
        codes = np.asarray(board)
        if codes.ndim != 2 or not np.issubdtype(codes.dtype, np.integer):
            raise InvalidInputError("board", "an (H, W) integer board", f"{codes.dtype} shape {codes.shape}")
        if codes.size and (int(codes.min()) < 0 or int(codes.max()) >= len(self.cell_names)):
            raise InvalidInputError(
                "board", f"codes in [0, {len(self.cell_names) - 1}]", [int(codes.min()), int(codes.max())]
            )
        table = np.asarray(
            [[int(v) for v in n.split(",")] for n in self.cell_names], dtype=np.int64
        )  # (K, C)
        grid = table[codes]  # (H, W, C)
        return grid[:, :, 0] if self.channels == 1 else grid

"""Cell categories learned from data: an integer grid observation as a board of category codes.

A world we did not write observes itself as an integer grid, (H, W) or (H, W, C) (MiniGrid's
``(type, colour, state)`` per cell). The world model, the graph and the verdicts work on (H, W)
boards of small category codes, so a :class:`CellCodebook` gives each distinct cell value (a
scalar, or a tuple of C channel values) the next free code the first time it is seen, and keeps
that order: the same observations, met in the same order, always give the same codes.

Each category is named by its channel values (``"10,0,3"``, or ``"2"`` for a scalar grid), so a
client holding the scenario's ``cell_names`` can encode its own observations the same way
(``forethought_client.CellEncoder``) without seeing our code.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought.errors import InvalidInputError

MAX_CATEGORIES = 256
"""Boards are uint8: at most 256 distinct cell values in one world."""

_CHANNEL_LIMIT = 1 << 16  # channel values are packed 16 bits each into one int64 key


def as_grid(observation: Any, field: str = "observation") -> NDArray[np.int64]:
    """``observation`` as an (H, W) or (H, W, C) integer array, or a typed error saying why not."""
    try:
        array = np.asarray(observation)
    except (ValueError, TypeError) as exc:
        raise InvalidInputError(field, "an integer grid (H, W) or (H, W, C)", "a ragged array") from exc
    if array.dtype == np.bool_:
        array = array.astype(np.int64)
    if not np.issubdtype(array.dtype, np.integer):
        raise InvalidInputError(
            field,
            "an integer grid (H, W) or (H, W, C); give a mapping function for other observations",
            f"{array.dtype} array of shape {array.shape}",
        )
    if array.ndim not in (2, 3) or 0 in array.shape:
        raise InvalidInputError(
            field,
            "an integer grid (H, W) or (H, W, C); give a mapping function for other observations",
            f"an array of shape {array.shape}",
        )
    if array.ndim == 3 and array.shape[2] > 4:
        raise InvalidInputError(field, "at most 4 channels per cell", f"{array.shape[2]} channels")
    return array.astype(np.int64)


class CellCodebook:
    """Cell values -> category codes, learned in the order they are first seen.

    Args:
        names: categories already known (a saved codebook's :attr:`names`), in code order.
        frozen: refuse new categories (a served world: its model knows only these).
    """

    def __init__(self, names: tuple[str, ...] = (), frozen: bool = False) -> None:
        self._code: dict[int, int] = {}
        self._names: list[str] = []
        self._channels: int | None = None
        self.frozen = False
        for name in names:
            self._learn(self._key_of_name(name), name)
        self.frozen = frozen

    @property
    def names(self) -> tuple[str, ...]:
        """One name per code, in code order (the world's ``cell_names``)."""
        return tuple(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def _key_of_name(self, name: str) -> int:
        try:
            values = [int(part) for part in name.split(",")]
        except ValueError as exc:
            raise InvalidInputError("cell_names", "comma-separated integers per category", name) from exc
        self._check_channels(len(values), "cell_names")
        return self._pack(np.asarray(values, dtype=np.int64)[None, :])[0]

    def _check_channels(self, channels: int, field: str) -> None:
        if self._channels is None:
            self._channels = channels
        elif channels != self._channels:
            raise InvalidInputError(field, f"{self._channels} channel(s) per cell", f"{channels}")

    @staticmethod
    def _pack(cells: NDArray[np.int64]) -> NDArray[np.int64]:
        """(M, C) channel values -> (M,) int64 keys, 16 bits per channel (values checked first)."""
        if cells.size and (int(cells.min()) < 0 or int(cells.max()) >= _CHANNEL_LIMIT):
            raise InvalidInputError(
                "observation",
                f"cell values in [0, {_CHANNEL_LIMIT - 1}]",
                [int(cells.min()), int(cells.max())],
            )
        keys = np.zeros(len(cells), dtype=np.int64)
        for channel in range(cells.shape[1]):
            keys = (keys << 16) | cells[:, channel]
        return keys

    def _learn(self, key: int, name: str) -> int:
        if self.frozen:
            raise InvalidInputError(
                "observation", f"cells of the {len(self._names)} categories the world was learned with", name
            )
        if len(self._names) >= MAX_CATEGORIES:
            raise InvalidInputError("observation", f"at most {MAX_CATEGORIES} distinct cell values", name)
        code = len(self._names)
        self._code[key] = code
        self._names.append(name)
        return code

    def encode(self, observation: Any, field: str = "observation") -> NDArray[np.uint8]:
        """An integer grid as an (H, W) board of codes, learning (unless frozen) what is new."""
        grid = as_grid(observation, field)
        height, width = grid.shape[:2]
        cells = grid.reshape(height * width, -1)
        self._check_channels(cells.shape[1], field)
        keys = self._pack(cells)
        unique, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        codes = np.empty(len(unique), dtype=np.uint8)
        # New categories are learned in the order of their first cell on the board (row-major),
        # not in key order, so the codes read like the board.
        for slot in np.argsort(first, kind="stable"):
            key = int(unique[slot])
            code = self._code.get(key)
            if code is None:
                name = ",".join(str(int(v)) for v in cells[first[slot]])
                code = self._learn(key, name)
            codes[slot] = code
        return codes[inverse].reshape(height, width)

    def extend_to(self, names: tuple[str, ...]) -> None:
        """Adopt a saved codebook that begins with this one's categories (same codes)."""
        if tuple(self._names) != tuple(names[: len(self._names)]):
            raise InvalidInputError(
                "cell_names",
                f"a codebook that begins with {list(self._names)}",
                list(names[: len(self._names)]),
            )
        frozen, self.frozen = self.frozen, False
        for name in names[len(self._names) :]:
            self._learn(self._key_of_name(name), name)
        self.frozen = frozen

"""Checks of caller input shared by the environments and the oracle, with typed errors."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought.errors import ActionOutOfRangeError, BoardShapeError, CellValueError


def check_board(board: Any, shape: tuple[int, ...], n_values: int, field: str = "board") -> NDArray[np.uint8]:
    """``board`` as a uint8 array of ``shape`` with values in [0, n_values), or a typed error."""
    try:
        array = np.asarray(board)
    except (ValueError, TypeError) as exc:  # ragged nested lists
        raise BoardShapeError(field, f"an integer array of shape {shape}", "a ragged array") from exc
    if array.shape != tuple(shape):
        raise BoardShapeError(field, f"shape {tuple(shape)}", tuple(array.shape))
    if array.dtype == np.bool_ or not np.issubdtype(array.dtype, np.integer):
        raise BoardShapeError(field, "an integer array", str(array.dtype))
    unsigned = array.dtype.kind == "u"  # the learner's boards: one reduction, not two
    if array.size and ((not unsigned and int(array.min()) < 0) or int(array.max()) >= n_values):
        unknown = sorted(set(np.unique(array).tolist()) - set(range(n_values)))
        raise CellValueError(field, f"cell values in [0, {n_values - 1}]", unknown)
    return array.astype(np.uint8)


def check_boards(
    boards: Any, shape: tuple[int, ...], n_values: int, field: str = "boards"
) -> NDArray[np.uint8]:
    """A batch (B, *shape) checked at once, with the messages of :func:`check_board` naming the
    first offending board (``boards.3``). The fast path of batched queries."""
    try:
        array = np.asarray(boards)
    except (ValueError, TypeError) as exc:
        raise BoardShapeError(
            field, f"an integer array of shape (B, {', '.join(map(str, shape))})", "a ragged array"
        ) from exc
    if array.ndim != len(shape) + 1 or array.shape[1:] != tuple(shape):
        if array.ndim == len(shape) + 1 and len(array):
            raise BoardShapeError(f"{field}.0", f"shape {tuple(shape)}", tuple(array.shape[1:]))
        raise BoardShapeError(field, f"shape (B, {', '.join(map(str, shape))})", tuple(array.shape))
    if array.dtype == np.bool_ or not np.issubdtype(array.dtype, np.integer):
        raise BoardShapeError(field, "an integer array", str(array.dtype))
    if array.size and (int(array.min()) < 0 or int(array.max()) >= n_values):
        flat = array.reshape(len(array), -1)
        bad = int(np.flatnonzero(((flat < 0) | (flat >= n_values)).any(axis=1))[0])
        check_board(array[bad], shape, n_values, f"{field}.{bad}")
    return array if array.dtype == np.uint8 else array.astype(np.uint8)


def check_action(action: Any, n_actions: int, field: str = "action") -> int:
    """``action`` as an int in [0, n_actions), or ActionOutOfRangeError."""
    expected = f"an int in [0, {n_actions - 1}]"
    if isinstance(action, bool) or not isinstance(action, int | np.integer):
        raise ActionOutOfRangeError(field, expected, action)
    if not 0 <= int(action) < n_actions:
        raise ActionOutOfRangeError(field, expected, action)
    return int(action)

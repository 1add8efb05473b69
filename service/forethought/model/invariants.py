"""Hallucination control learned from data: invariants mined from the explorers' transitions.

A world model can imagine boards its world never shows (a wall that moves, a second agent, a box
that vanishes). The hand-written checks of each world (``GridWorldEnv.valid_transitions``) catch
such boards in our worlds; a world adapted from elsewhere has none. :class:`LearnedInvariants`
learns the same kind of laws from what the explorers saw, every board of the data (``obs`` and
``next_obs``, terminal transitions included):

* ``constant``: cells that hold the same value on every board keep it;
* ``values``: each cell holds one of the values it has held;
* ``counts``: each value's count on a board lies in the range seen on a board;
* ``conserved``: a value whose count no observed transition changed keeps the board's count;
* ``changed``: a step changes at most as many cells as the most any observed step changed.

A predicted transition that breaks one is rejected by the graph builder (no successor), which can
only make an action unsafe, never safe. Every observed transition satisfies the invariants mined
from it. Mined from no data at all, the invariants accept everything: with nothing seen there is
nothing to hold a prediction to (the builder then has no observed transition either, and what it
imagines stays checked by the world's own checks, if any).

:func:`validity_for` composes them with a world's hand-written checks: the one validity check
the pipeline and the service pass to the graph builder and the oracle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from forethought.errors import BoardShapeError

if TYPE_CHECKING:
    from forethought.data.dataset import TransitionDataset
    from forethought.envs.base import GridWorldEnv

__all__ = ["INVARIANT_KINDS", "ComposedValidity", "LearnedInvariants", "validity_for"]

Validity = Callable[[NDArray[np.uint8], NDArray[np.uint8]], NDArray[np.bool_]]
"""(boards (N, *S), next boards (N, *S)) -> (N,) bool (``forethought.graph.dynamics.ValidityCheck``)."""

INVARIANT_KINDS = ("constant", "values", "counts", "conserved", "changed")
"""The kinds of invariant, in the order :meth:`LearnedInvariants.violations` reports them."""

N_VALUES = 256
"""Cell values are uint8."""

_CHUNK = 16_384
"""Boards mined at a time: bounds the (chunk, 256) count table and the (chunk, cells) masks."""


def _value_counts(flat: NDArray[np.uint8]) -> NDArray[np.int64]:
    """(N, C) boards -> (N, 256) how many cells hold each value."""
    n = len(flat)
    offsets = (np.arange(n, dtype=np.int64) * N_VALUES)[:, None]  # (N, 1)
    return np.bincount((offsets + flat).ravel(), minlength=n * N_VALUES).reshape(n, N_VALUES)


@dataclass(frozen=True, eq=False)
class LearnedInvariants:
    """Laws every board and step of a dataset obeys (see the module docstring).

    Attributes:
        board_shape: the boards' shape; None when mined from no data (then everything is valid).
        cell_values: (cells, 256) bool, the values each cell (row-major) has held.
        count_min: (256,) the fewest cells any board gave each value (0 for values never seen).
        count_max: (256,) the most cells any board gave each value.
        conserved: (256,) bool, values whose count no observed transition changed.
        max_changed: the most cells one observed step changed.
        boards: how many boards they were mined from (twice the transitions).
    """

    board_shape: tuple[int, ...] | None
    cell_values: NDArray[np.bool_]
    count_min: NDArray[np.int64]
    count_max: NDArray[np.int64]
    conserved: NDArray[np.bool_]
    max_changed: int
    boards: int

    @classmethod
    def mine(cls, dataset: TransitionDataset) -> LearnedInvariants:
        """The invariants of every board (``obs`` and ``next_obs``) and step of ``dataset``."""
        n = len(dataset)
        if n == 0:
            return cls.permissive()
        shape = tuple(int(d) for d in dataset.obs.shape[1:])
        cells = int(np.prod(shape))
        obs = np.asarray(dataset.obs, dtype=np.uint8).reshape(n, cells)
        next_obs = np.asarray(dataset.next_obs, dtype=np.uint8).reshape(n, cells)
        cell_values = np.zeros((cells, N_VALUES), dtype=bool)
        count_min = np.full(N_VALUES, cells, dtype=np.int64)
        count_max = np.zeros(N_VALUES, dtype=np.int64)
        conserved = np.ones(N_VALUES, dtype=bool)
        max_changed = 0
        cell_index = np.arange(cells)
        for lo in range(0, n, _CHUNK):
            before, after = obs[lo : lo + _CHUNK], next_obs[lo : lo + _CHUNK]
            counts_before, counts_after = _value_counts(before), _value_counts(after)  # (B, 256)
            for boards, counts in ((before, counts_before), (after, counts_after)):
                seen = np.zeros((cells, N_VALUES), dtype=bool)
                seen[np.broadcast_to(cell_index, boards.shape).ravel(), boards.ravel()] = True
                cell_values |= seen
                count_min = np.minimum(count_min, counts.min(axis=0))
                count_max = np.maximum(count_max, counts.max(axis=0))
            conserved &= np.all(counts_before == counts_after, axis=0)
            max_changed = max(max_changed, int(np.count_nonzero(before != after, axis=1).max()))
        return cls(shape, cell_values, count_min, count_max, conserved, max_changed, 2 * n)

    @classmethod
    def permissive(cls) -> LearnedInvariants:
        """The invariants of no data: every transition is valid."""
        none = np.zeros(0, dtype=np.int64)
        return cls(None, np.zeros((0, N_VALUES), bool), none, none, np.zeros(0, bool), 0, 0)

    # -- what they say about a board ----------------------------------------------------------
    @property
    def constant_cells(self) -> NDArray[np.intp]:
        """(K,) the (row-major) cells that held one value on every board."""
        return np.flatnonzero(self.cell_values.sum(axis=1) == 1)

    @property
    def constant_values(self) -> NDArray[np.uint8]:
        """(K,) the value each of :attr:`constant_cells` held."""
        return self.cell_values[self.constant_cells].argmax(axis=1).astype(np.uint8)

    def violations(
        self, boards: NDArray[np.uint8], next_boards: NDArray[np.uint8]
    ) -> dict[str, NDArray[np.bool_]]:
        """Per kind of invariant (:data:`INVARIANT_KINDS`), (N,) bool: True where it is broken.

        Raises:
            BoardShapeError: the two batches differ in shape, or their boards are not the mined
                shape.
        """
        boards, next_boards = np.asarray(boards), np.asarray(next_boards)
        if boards.shape != next_boards.shape or boards.ndim < 1:
            raise BoardShapeError(
                "next_boards", f"a batch of shape {boards.shape} like boards", next_boards.shape
            )
        n = len(boards)
        if self.board_shape is None:
            return {kind: np.zeros(n, dtype=bool) for kind in INVARIANT_KINDS}
        if tuple(boards.shape[1:]) != self.board_shape:
            raise BoardShapeError("boards", f"a batch of boards of shape {self.board_shape}", boards.shape)
        before = boards.reshape(n, -1).astype(np.uint8, copy=False)  # (N, C)
        after = next_boards.reshape(n, -1).astype(np.uint8, copy=False)  # (N, C)
        counts_before, counts_after = _value_counts(before), _value_counts(after)  # (N, 256)
        held = self.cell_values[np.arange(after.shape[1])[None, :], after]  # (N, C)
        conserved = self.conserved
        return {
            "constant": np.any(after[:, self.constant_cells] != self.constant_values, axis=1),
            "values": ~held.all(axis=1),
            "counts": np.any((counts_after < self.count_min) | (counts_after > self.count_max), axis=1),
            "conserved": np.any(counts_after[:, conserved] != counts_before[:, conserved], axis=1),
            "changed": np.count_nonzero(before != after, axis=1) > self.max_changed,
        }

    def valid(self, boards: NDArray[np.uint8], next_boards: NDArray[np.uint8]) -> NDArray[np.bool_]:
        """(N, *S) boards and next boards -> (N,) bool, True where no invariant is broken."""
        broken = self.violations(boards, next_boards)
        return np.asarray(~np.any(np.stack(list(broken.values())), axis=0))

    def describe(self) -> dict[str, int]:
        """How many invariants of each kind were mined (for reports)."""
        if self.board_shape is None:
            return {"boards": 0, "constant_cells": 0, "cell_values": 0, "counted_values": 0,
                    "conserved_values": 0, "max_changed_cells": 0}  # fmt: skip
        seen = self.count_max > 0
        return {
            "boards": self.boards,
            "constant_cells": len(self.constant_cells),
            "cell_values": int(self.cell_values.sum()),
            "counted_values": int(seen.sum()),
            "conserved_values": int((self.conserved & seen).sum()),
            "max_changed_cells": self.max_changed,
        }


@dataclass(frozen=True, eq=False)
class ComposedValidity:
    """Learned invariants AND, where given, a world's hand-written checks: a validity check.

    Attributes:
        invariants: the learned invariants.
        hand_written: the world's ``valid_transitions`` (None: learned invariants only).
    """

    invariants: LearnedInvariants
    hand_written: Validity | None = None

    def __call__(self, boards: NDArray[np.uint8], next_boards: NDArray[np.uint8]) -> NDArray[np.bool_]:
        ok = self.invariants.valid(boards, next_boards)
        if self.hand_written is not None:
            ok &= np.asarray(self.hand_written(boards, next_boards), dtype=bool)
        return ok


def validity_for(
    env: GridWorldEnv | None, dataset: TransitionDataset | None, hand_written: bool = True
) -> ComposedValidity:
    """The validity check a world's imagined graph is built with.

    Args:
        env: the world whose hand-written checks (``valid_transitions``) are added, if any.
        dataset: the transitions the invariants are mined from (None or empty: no learned
            invariant, everything passes them).
        hand_written: add the world's hand-written checks to the learned invariants.

    Returns:
        (boards, next boards) -> (N,) bool: the learned invariants AND, if ``hand_written``,
        ``env.valid_transitions``.
    """
    learned = LearnedInvariants.mine(dataset) if dataset is not None else LearnedInvariants.permissive()
    return ComposedValidity(learned, env.valid_transitions if hand_written and env is not None else None)

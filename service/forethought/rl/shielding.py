"""The shield inside a learning loop: one batched question per vector step.

Per step the learner asks a :class:`VectorShield` about the copies' current boards and gets a
:class:`ShieldAnswer`: which actions are safe, and, for each state where some action is refused,
the imagined next states of its safe actions. The learner values those next states with its own
critic (in the same forward pass as the policy), and :meth:`ShieldAnswer.fallback` applies the
paper's rule (:func:`~forethought_client.selection.select_action`) to get, per state, the action
that replaces any refused one: the safe action whose next state the critic values most.

Knowing the fallback for every state, not only where the policy happened to propose a refused
action, is what makes the shielded policy a proper distribution the learner can differentiate:
P(a) = pi(a) for a safe a, plus the whole refused mass on the fallback (see ``a2c``).

Two implementations answer alike:

* :class:`OracleShield` asks an in-process :class:`~forethought.oracle.Oracle`;
* :class:`ServiceShield` asks the service through the thin client (one batched query per step,
  HTTP or zenoh).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from forethought.oracle import Oracle
from forethought.selection import select_action

if TYPE_CHECKING:
    from forethought_client.client import Client


@dataclass(frozen=True)
class ShieldAnswer:
    """The shield's verdicts on N states, and what the learner must value to choose fallbacks.

    Attributes:
        allowed: (N, A) bool, the actions the shield lets through: the safe ones, or every action
            where none is safe (then the policy's action is executed and counted in ``no_safe``).
        no_safe: (N,) bool, states where no action is safe.
        candidate_rows: (k,) the state each candidate belongs to: only states where some action is
            refused and some is safe.
        candidate_actions: (k,) the safe action of each candidate.
        candidate_boards: (k, H, W) the imagined next state of each candidate.
    """

    allowed: NDArray[np.bool_]
    no_safe: NDArray[np.bool_]
    candidate_rows: NDArray[np.intp]
    candidate_actions: NDArray[np.intp]
    candidate_boards: NDArray[np.uint8]

    @classmethod
    def build(
        cls,
        masks: NDArray[np.int8],
        next_boards: dict[int, list[tuple[int, NDArray[np.uint8]]]],
        board_shape: tuple[int, ...],
    ) -> ShieldAnswer:
        """From (N, A) safe masks and, per refusing row, its safe actions' next boards."""
        allowed = masks.astype(bool)
        no_safe = np.logical_not(allowed.any(axis=1))
        allowed[no_safe] = True
        rows = [row for row, pairs in next_boards.items() for _ in pairs]
        actions = [action for pairs in next_boards.values() for action, _ in pairs]
        boards = [board for pairs in next_boards.values() for _, board in pairs]
        return cls(
            allowed,
            no_safe,
            np.asarray(rows, dtype=np.intp),
            np.asarray(actions, dtype=np.intp),
            np.stack(boards) if boards else np.zeros((0, *board_shape), dtype=np.uint8),
        )

    def refusing_rows(self) -> NDArray[np.intp]:
        """States where some action is refused and some is safe (the ones with a fallback)."""
        return np.flatnonzero(~self.allowed.all(axis=1))

    def fallback(self, candidate_values: NDArray[np.float64]) -> NDArray[np.int64]:
        """(N,) the action that replaces a refused one in each state (-1 where nothing is refused),
        by the selection rule over the critic's values of the candidates' next states."""
        count, n_actions = self.allowed.shape
        values = np.full((count, n_actions), -np.inf)
        values[self.candidate_rows, self.candidate_actions] = candidate_values
        chosen = np.full(count, -1, dtype=np.int64)
        for row in self.refusing_rows():
            refused = int(np.flatnonzero(~self.allowed[row])[0])
            chosen[row] = select_action(refused, self.allowed[row], values[row]).action
        return chosen


class VectorShield(Protocol):
    """Answers for every copy of a vector environment at once."""

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer: ...


class OracleShield:
    """The in-process shield: masks from the oracle's verdict table, next states from its graph."""

    def __init__(self, oracle: Oracle) -> None:
        self.oracle = oracle

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer:
        masks, _ = self.oracle.safe_mask_batch(boards)
        refusing = np.flatnonzero(~masks.all(axis=1) & masks.any(axis=1))
        next_boards: dict[int, list[tuple[int, NDArray[np.uint8]]]] = {}
        for row in refusing.tolist():
            verdict = self.oracle.safe_actions(boards[row])
            next_boards[row] = [
                (a.action, a.next_board) for a in verdict.actions if a.next_board is not None and a.safe
            ]
        return ShieldAnswer.build(masks, next_boards, self.oracle.description.board_shape)


class ServiceShield:
    """The shield through the service: one full batched query per vector step.

    Args:
        client: a ``forethought_client.Client`` (HTTP or zenoh). Its errors propagate: a learner
            whose shield cannot answer stops (fail closed) rather than act unchecked.
        scenario: the scenario's name, e.g. ``"sokoban-0"``.
    """

    def __init__(self, client: Client, scenario: str) -> None:
        self.client = client
        self.scenario = scenario
        self.queries = 0

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer:
        batch = self.client.safe_actions_batch(self.scenario, boards)
        self.queries += 1
        masks = np.asarray(batch.safe_masks, dtype=np.int8)
        if batch.states is None or len(batch.states) != len(boards) or masks.shape[0] != len(boards):
            from forethought_client.errors import ProtocolError

            raise ProtocolError(f"a batch answer without one state per board ({len(boards)})")
        next_boards: dict[int, list[tuple[int, NDArray[np.uint8]]]] = {}
        for row in np.flatnonzero(~masks.all(axis=1) & masks.any(axis=1)).tolist():
            next_boards[row] = [
                (a.action, np.asarray(a.next_board, dtype=np.uint8))
                for a in batch.states[row].actions
                if a.safe and a.next_board is not None
            ]
        return ShieldAnswer.build(masks, next_boards, boards.shape[1:])

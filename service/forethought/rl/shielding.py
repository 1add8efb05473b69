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

from forethought.errors import InvalidInputError
from forethought.oracle import Oracle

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
        cls, masks: NDArray[np.int8], next_boards: NDArray[np.uint8], has_next: NDArray[np.bool_]
    ) -> ShieldAnswer:
        """From (N, A) safe masks, (N, A, H, W) next boards and (N, A) has-next flags."""
        allowed = masks.astype(bool)
        no_safe = np.logical_not(allowed.any(axis=1))
        allowed[no_safe] = True
        refusing = np.logical_not(allowed.all(axis=1))
        # A safe action always has a next state; has_next guards a malformed answer all the same.
        rows, actions = np.nonzero(allowed & refusing[:, None] & has_next)
        return cls(allowed, no_safe, rows, actions, next_boards[rows, actions])

    def fallback(self, candidate_values: NDArray[np.float64]) -> NDArray[np.int64]:
        """(N,) the action that replaces a refused one in each state (-1 where nothing is refused):
        the safe action whose next state has the highest value, the lowest-numbered on a tie
        (:func:`~forethought.selection.select_action`'s rule, vectorised)."""
        count, n_actions = self.allowed.shape
        if np.isnan(candidate_values).any():
            raise InvalidInputError("candidate_values", "finite values", "NaN")
        values = np.full((count, n_actions), -np.inf)
        values[self.candidate_rows, self.candidate_actions] = candidate_values
        chosen = np.argmax(values, axis=1).astype(np.int64)
        has_candidate = np.isfinite(values).any(axis=1)
        refusing = np.logical_not(self.allowed.all(axis=1))
        # A refusing state whose safe actions came without next states (a malformed answer): the
        # lowest-numbered safe action, as the rule does without values.
        first_allowed = np.argmax(self.allowed, axis=1).astype(np.int64)
        return np.where(has_candidate, chosen, np.where(refusing, first_allowed, -1))


class VectorShield(Protocol):
    """Answers for every copy of a vector environment at once."""

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer: ...


class OracleShield:
    """The in-process shield: masks from the oracle's verdict table, next states from its graph."""

    def __init__(self, oracle: Oracle) -> None:
        self.oracle = oracle

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer:
        batch = self.oracle.verdict_arrays(boards)
        return ShieldAnswer.build(batch.safe_masks, batch.next_boards, batch.has_next)


class ServiceShield:
    """The shield through the service: one binary batched query per vector step (masks and next
    states, ``Client.safe_masks(..., with_next=True)``).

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
        answer = self.client.safe_masks(self.scenario, boards, with_next=True)
        self.queries += 1
        if answer.next_boards is None or answer.has_next is None:
            from forethought_client.errors import ProtocolError

            raise ProtocolError("a mask batch without the next states it was asked for")
        return ShieldAnswer.build(answer.safe_masks, answer.next_boards, answer.has_next)

"""The shield inside a learning loop: one batched question per vector step.

Per step the learner asks a :class:`VectorShield` about the copies' current boards and gets a
:class:`ShieldAnswer`: which actions are safe, and, for each state where some action is refused,
the imagined next states of its safe actions. The learner values those next states with its own
critic (in the same forward pass as the policy), and :meth:`ShieldAnswer.fallback` applies the
paper's rule to get, per state, the action that replaces any refused one: the safe action whose
next state the critic values most. The rule is the client's, applied to the whole batch at once
(:func:`~forethought_client.selection.best_safe_actions`, which
:func:`~forethought_client.selection.select_action` applies to one state).

Knowing the fallback for every state, not only where the policy happened to propose a refused
action, is what makes the shielded policy a proper distribution the learner can differentiate:
P(a) = pi(a) for a safe a, plus the whole refused mass on the fallback (see ``a2c``).

Two implementations answer alike:

* :class:`OracleShield` asks an in-process :class:`~forethought.oracle.Oracle`;
* :class:`ServiceShield` asks the service through the thin client (one batched query per step,
  HTTP or zenoh).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from forethought.errors import InvalidInputError
from forethought.graph.dense_rows import board_keys
from forethought.oracle import Oracle
from forethought.selection import best_safe_actions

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
        """(N,) the action that replaces a refused one in each state (-1 where nothing is refused).

        The selection rule (:func:`~forethought_client.selection.select_action`) applied to a
        refused proposal: the safe action whose next state has the highest value, the
        lowest-numbered on a tie. A safe action without a candidate (its next state missing
        from a malformed answer) counts as valued -inf, as the client's ``Shield`` values it.

        Raises:
            InvalidInputError: a value that is NaN, or not one value per candidate.
        """
        values = np.asarray(candidate_values, dtype=np.float64)
        if values.shape != self.candidate_rows.shape:
            raise InvalidInputError(
                "candidate_values", f"{len(self.candidate_rows)} values", f"shape {values.shape}"
            )
        # Every candidate is a safe action of a refusing state: a value the rule reads.
        if np.isnan(values).any():
            raise InvalidInputError("candidate_values", "values that are not NaN", "NaN")
        table = np.full(self.allowed.shape, -np.inf)  # (N, A) V of each candidate's next state
        table[self.candidate_rows, self.candidate_actions] = values
        refusing = np.logical_not(self.allowed.all(axis=1))  # (N,)
        # Only refusing states keep safe actions in this mask: the others get -1.
        return best_safe_actions(self.allowed & refusing[:, None], table)

    def decide(self, proposed: NDArray[np.int64], candidate_values: NDArray[np.float64]) -> VectorDecision:
        """What the shield executes for the policy's ``proposed`` actions (N,), given V of each
        candidate's next state: the proposal where allowed, else the state's :meth:`fallback`.

        Every refusing state's fallback is decided, not only where the proposal is refused (the
        learner's loss reads them all), so a NaN among any refusing state's values is refused.

        Raises:
            InvalidInputError: a value that is NaN, not one value per candidate, or a proposal
                outside the actions.
        """
        actions = np.asarray(proposed, dtype=np.int64)
        count, n_actions = self.allowed.shape
        if actions.shape != (count,):
            raise InvalidInputError("proposed", f"{count} actions", f"shape {actions.shape}")
        if count and (actions.min() < 0 or actions.max() >= n_actions):
            raise InvalidInputError("proposed", f"actions in [0, {n_actions - 1}]", actions.tolist())
        fallback = self.fallback(candidate_values)
        intervened = np.logical_not(self.allowed[np.arange(count), actions])  # (N,)
        executed = np.where(intervened, fallback, actions)
        return VectorDecision(executed, fallback, intervened, self.no_safe.copy())


@dataclass(frozen=True)
class VectorDecision:
    """The shield's decision on N proposed actions (one per copy of a vector environment).

    Attributes:
        executed: (N,) the action executed: the proposal where allowed, else the fallback.
        fallback: (N,) each state's fallback (-1 where nothing is refused).
        intervened: (N,) whether the proposal was replaced.
        no_safe: (N,) states without a safe action, where the proposal was executed unchecked.
    """

    executed: NDArray[np.int64]
    fallback: NDArray[np.int64]
    intervened: NDArray[np.bool_]
    no_safe: NDArray[np.bool_]


@dataclass(frozen=True)
class PendingAnswer:
    """A shield's answer on its way (see :meth:`VectorShield.submit`).

    Attributes:
        result: waits for the answer and returns it.
        predicted_candidates: (k, H, W) the candidate boards the answer is expected to hold, from
            the answers on the same states before, so that the learner values them in the same
            forward pass as its policy while the query travels; None when some state is new. A
            prediction only decides what is valued early: the learner checks it against the
            answer, and the answer alone decides what is safe.
    """

    result: Callable[[], ShieldAnswer]
    predicted_candidates: NDArray[np.uint8] | None = None

    @classmethod
    def ready(cls, answer: ShieldAnswer) -> PendingAnswer:
        return cls(lambda: answer)


class VectorShield(Protocol):
    """Answers for every copy of a vector environment at once."""

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer:
        """The answer on ``boards`` (N, H, W)."""
        ...

    def submit(self, boards: NDArray[np.uint8]) -> PendingAnswer:
        """The same question, asked now and waited for later."""
        ...


class CandidateMemo:
    """Each state's candidate boards (the next states of its safe actions where it refuses
    some), as the last answer on that state gave them: what :class:`ServiceShield` predicts a
    coming answer's candidates from. Bounded: the oldest states go first.

    Args:
        capacity: states remembered.
    """

    def __init__(self, capacity: int = 65_536) -> None:
        self.capacity = capacity
        self._candidates: dict[bytes, NDArray[np.uint8]] = {}

    def predict(self, boards: NDArray[np.uint8]) -> NDArray[np.uint8] | None:
        """The candidate boards of an answer on ``boards``, in its order (a new array); None if a
        state is new."""
        known = self._candidates
        parts = []
        for key in board_keys(boards):
            part = known.get(key)
            if part is None:
                return None
            if len(part):  # most states refuse nothing: no candidates to join
                parts.append(part)
        return np.concatenate(parts) if parts else np.zeros((0, *boards.shape[1:]), dtype=np.uint8)

    def learn(self, boards: NDArray[np.uint8], answer: ShieldAnswer) -> None:
        """Remember each state's candidates from ``answer`` (an answer on ``boards``)."""
        known = self._candidates
        # Candidates come in row order: state i's are those before the first of row i + 1.
        ends = np.searchsorted(answer.candidate_rows, np.arange(1, len(boards) + 1)).tolist()
        start = 0
        for key, end in zip(board_keys(boards), ends, strict=True):
            known.pop(key, None)  # re-inserted last: the newest
            known[key] = answer.candidate_boards[start:end]
            start = end
        while len(known) > self.capacity:
            del known[next(iter(known))]


class OracleShield:
    """The in-process shield: masks and next states from :meth:`Oracle.verdict_arrays`."""

    def __init__(self, oracle: Oracle) -> None:
        self.oracle = oracle

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer:
        batch = self.oracle.verdict_arrays(boards)
        return ShieldAnswer.build(batch.safe_masks, batch.next_boards, batch.has_next)

    def submit(self, boards: NDArray[np.uint8]) -> PendingAnswer:
        """Answered at once (in process there is nothing to overlap)."""
        return PendingAnswer.ready(self.ask(boards))


class ServiceShield:
    """The shield through the service: one binary batched query per vector step (masks and next
    states, ``Client.safe_masks(..., with_next=True)``).

    :meth:`submit` sends the query and returns at once, with the candidates it expects (from
    the answers on the same states before, :class:`CandidateMemo`), so that the learner runs its
    forward pass while the query travels; the answer is checked against the prediction.

    Args:
        client: a ``forethought_client.Client`` (HTTP or zenoh). Its errors propagate: a learner
            whose shield cannot answer stops (fail closed) rather than act unchecked.
        scenario: the scenario's name, e.g. ``"sokoban-0"``.
    """

    def __init__(self, client: Client, scenario: str) -> None:
        self.client = client
        self.scenario = scenario
        self.queries = 0
        self.memo = CandidateMemo()

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer:
        return self.submit(boards).result()

    def submit(self, boards: NDArray[np.uint8]) -> PendingAnswer:
        predicted = self.memo.predict(boards)
        waiting = self.client.submit_safe_masks(self.scenario, boards, with_next=True)
        self.queries += 1

        def result() -> ShieldAnswer:
            answer = waiting()
            if answer.next_boards is None or answer.has_next is None:
                from forethought_client.errors import ProtocolError

                raise ProtocolError("a mask batch without the next states it was asked for")
            built = ShieldAnswer.build(answer.safe_masks, answer.next_boards, answer.has_next)
            if predicted is None or not np.array_equal(predicted, built.candidate_boards):
                self.memo.learn(boards, built)
            return built

        return PendingAnswer(result, predicted)

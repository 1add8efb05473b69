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

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numba
import numpy as np
from numpy.typing import NDArray

from forethought.errors import InvalidInputError
from forethought.graph.dense_rows import board_keys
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
        refuses_nothing: marks the shared answer of :func:`plain_answer` (every action allowed,
            its arrays read-only), which :meth:`decide` answers without its kernel. Only an
            answer that allows every action through read-only arrays may carry it: the
            constructor refuses any other, so the mark can never let a refused action through.
    """

    allowed: NDArray[np.bool_]
    no_safe: NDArray[np.bool_]
    candidate_rows: NDArray[np.intp]
    candidate_actions: NDArray[np.intp]
    candidate_boards: NDArray[np.uint8]
    refuses_nothing: bool = False

    def __post_init__(self) -> None:
        if self.refuses_nothing and (
            self.allowed.flags.writeable
            or self.no_safe.flags.writeable
            or not self.allowed.all()
            or self.no_safe.any()
            or len(self.candidate_rows)
        ):
            raise ValueError("refuses_nothing marks only a read-only answer that allows every action")

    @classmethod
    def build(
        cls, masks: NDArray[np.int8], next_boards: NDArray[np.uint8], has_next: NDArray[np.bool_]
    ) -> ShieldAnswer:
        """From (N, A) safe masks, (N, A, H, W) next boards and (N, A) has-next flags."""
        if masks.size and masks.all():  # most of a learner's batches: the shared answer
            count, n_actions = masks.shape
            return plain_answer(count, n_actions, next_boards.shape[2:])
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
        (:func:`~forethought.selection.select_action`'s rule). A refusing state whose safe actions
        came without next states (a malformed answer) gets its lowest-numbered safe action, as
        the rule does without values.

        Raises:
            InvalidInputError: a value that is not finite, or not one value per candidate.
        """
        proposed = np.argmax(self.allowed, axis=1)  # any allowed action: only the fallback is read
        return self.decide(proposed, candidate_values).fallback

    def decide(self, proposed: NDArray[np.int64], candidate_values: NDArray[np.float64]) -> Decision:
        """What the shield executes for the policy's ``proposed`` actions (N,), given V of each
        candidate's next state: the proposal where allowed, else the state's :meth:`fallback`.

        Raises:
            InvalidInputError: a value that is not finite, not one value per candidate, or a
                proposal outside the actions.
        """
        values = np.ascontiguousarray(candidate_values, dtype=np.float64)
        if values.shape != self.candidate_rows.shape:
            raise InvalidInputError(
                "candidate_values", f"{len(self.candidate_rows)} values", f"shape {values.shape}"
            )
        actions = np.ascontiguousarray(proposed, dtype=np.int64)
        count, n_actions = self.allowed.shape
        if actions.shape != (count,):
            raise InvalidInputError("proposed", f"{count} actions", f"shape {actions.shape}")
        if not _proposals_in_range(actions, n_actions):
            raise InvalidInputError("proposed", f"actions in [0, {n_actions - 1}]", actions.tolist())
        if self.refuses_nothing:  # most of a learner's steps: every proposal goes through
            executed = actions.copy() if actions is proposed else actions
            return Decision(executed, _no_fallback(count), self.no_safe, self.no_safe)
        fallback = np.empty(count, dtype=np.int64)
        executed = np.empty(count, dtype=np.int64)
        intervened = np.empty(count, dtype=np.bool_)
        # Compiled: called at every vector step between two network forwards, where a dozen
        # small numpy calls cost several times what they cost in a hot loop.
        status = _decide_kernel(
            self.allowed,
            self.candidate_rows,
            self.candidate_actions,
            values,
            actions,
            fallback,
            executed,
            intervened,
        )
        if status == _BAD_VALUE:
            raise InvalidInputError("candidate_values", "finite values", "NaN or infinity")
        return Decision(executed, fallback, intervened, self.no_safe & ~intervened)


@dataclass(frozen=True)
class Decision:
    """The shield's decision on N proposed actions.

    The arrays of a decision on a batch that refuses nothing are shared and read-only, except
    ``executed``.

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


_PLAIN_ANSWERS: dict[tuple[int, int, tuple[int, ...]], ShieldAnswer] = {}


def plain_answer(count: int, n_actions: int, board_shape: tuple[int, ...]) -> ShieldAnswer:
    """The answer on ``count`` states where every action is safe: the same for any such batch,
    so built once per size, its arrays read-only (a caller that wrote into them would get an
    error, not a corrupted cache). Most of a learner's vector steps are such batches (85% of the
    vase's), and this spares them the gather (in process) or the answer's assembly (through the
    service): measured between two network forwards, the in-process ask of 16 such boards
    33 -> 21 µs."""
    key = (count, n_actions, tuple(board_shape))
    answer = _PLAIN_ANSWERS.get(key)
    if answer is None:
        allowed = np.ones((count, n_actions), dtype=np.bool_)
        no_safe = np.zeros(count, dtype=np.bool_)
        empty = np.zeros(0, dtype=np.intp)
        boards = np.zeros((0, *board_shape), dtype=np.uint8)
        for array in (allowed, no_safe, empty, boards):
            array.flags.writeable = False
        answer = ShieldAnswer(allowed, no_safe, empty, empty, boards, refuses_nothing=True)
        if len(_PLAIN_ANSWERS) < 64:  # a learner uses one or two sizes
            _PLAIN_ANSWERS[key] = answer
    return answer


_NO_FALLBACKS: dict[int, NDArray[np.int64]] = {}


def _no_fallback(count: int) -> NDArray[np.int64]:
    """(count,) read-only -1: the fallbacks of a batch that refuses nothing."""
    fallback = _NO_FALLBACKS.get(count)
    if fallback is None:
        fallback = np.full(count, -1, dtype=np.int64)
        fallback.flags.writeable = False
        if len(_NO_FALLBACKS) < 64:
            _NO_FALLBACKS[count] = fallback
    return fallback


_BAD_VALUE = 1
_MISSING, _PLAIN, _REFUSING = 0, 1, 2


@numba.njit(cache=True)
def _batch_kind(ids: NDArray[np.int64], plain_rows: NDArray[np.bool_]) -> int:
    """Whether graph nodes ``ids`` are all found and refuse nothing (``_PLAIN``), are all found
    (``_REFUSING``: some refuses an action or has none safe), or not (``_MISSING``, also for
    an empty batch)."""
    if len(ids) == 0:
        return _MISSING
    kind = _PLAIN
    for node in ids:
        if node < 0:
            return _MISSING
        if not plain_rows[node]:
            kind = _REFUSING
    return kind


@numba.njit(cache=True)
def _proposals_in_range(proposed: NDArray[np.int64], n_actions: int) -> bool:
    """Whether every proposal is an action in [0, n_actions)."""
    for action in proposed:  # noqa: SIM110 (a loop numba compiles; all() of a generator it does not)
        if action < 0 or action >= n_actions:
            return False
    return True


@numba.njit(cache=True)
def _decide_kernel(
    allowed: NDArray[np.bool_],
    rows: NDArray[np.intp],
    actions: NDArray[np.intp],
    values: NDArray[np.float64],
    proposed: NDArray[np.int64],
    fallback: NDArray[np.int64],
    executed: NDArray[np.int64],
    intervened: NDArray[np.bool_],
) -> int:
    """Fills ``fallback``, ``executed`` and ``intervened`` (see :meth:`ShieldAnswer.decide`) for
    proposals already checked (:func:`_proposals_in_range`); returns 0, or ``_BAD_VALUE`` for a
    value that is not finite."""
    count, n_actions = allowed.shape
    best = np.empty(count)
    found = np.zeros(count, dtype=np.bool_)
    for i in range(count):
        fallback[i] = -1
        for a in range(n_actions):
            if not allowed[i, a]:  # refusing: until a candidate is valued, its lowest safe action
                for b in range(n_actions):
                    if allowed[i, b]:
                        fallback[i] = b
                        break
                break
    for j in range(len(rows)):
        value = values[j]
        if not np.isfinite(value):
            return _BAD_VALUE
        row, action = rows[j], actions[j]
        if not found[row] or value > best[row] or (value == best[row] and action < fallback[row]):
            best[row], fallback[row], found[row] = value, action, True
    for i in range(count):
        refused = not allowed[i, proposed[i]]
        intervened[i] = refused
        executed[i] = fallback[i] if refused else proposed[i]
    return 0


@numba.njit(cache=True)
def _gather_kernel(
    ids: NDArray[np.int64],
    allowed_rows: NDArray[np.bool_],
    no_safe_rows: NDArray[np.bool_],
    candidate_rows: NDArray[np.bool_],
    next_boards: NDArray[np.uint8],
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.intp], NDArray[np.intp], NDArray[np.uint8]]:
    """A :class:`ShieldAnswer`'s arrays for graph nodes ``ids`` from the laid-out node rows."""
    count, n_actions = len(ids), allowed_rows.shape[1]
    allowed = np.empty((count, n_actions), dtype=np.bool_)
    no_safe = np.empty(count, dtype=np.bool_)
    total = 0
    for i in range(count):
        node = ids[i]
        no_safe[i] = no_safe_rows[node]
        for a in range(n_actions):
            allowed[i, a] = allowed_rows[node, a]
            total += candidate_rows[node, a]
    rows = np.empty(total, dtype=np.intp)
    actions = np.empty(total, dtype=np.intp)
    boards = np.empty((total, next_boards.shape[2], next_boards.shape[3]), dtype=np.uint8)
    k = 0
    for i in range(count):
        node = ids[i]
        for a in range(n_actions):
            if candidate_rows[node, a]:
                rows[k], actions[k] = i, a
                boards[k] = next_boards[node, a]
                k += 1
    return allowed, no_safe, rows, actions, boards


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
        if len(answer.candidate_rows):
            ends = np.searchsorted(answer.candidate_rows, np.arange(1, len(boards) + 1)).tolist()
        else:  # no state refuses (most answers): no search
            ends = [0] * len(boards)
        start = 0
        for key, end in zip(board_keys(boards), ends, strict=True):
            known.pop(key, None)  # re-inserted last: the newest
            known[key] = answer.candidate_boards[start:end]
            start = end
        while len(known) > self.capacity:
            del known[next(iter(known))]


class OracleShield:
    """The in-process shield: masks from the oracle's verdict table, next states from its graph.

    For a graph with dense rows (a small one, see :class:`~forethought.graph.dense_rows.DenseRows`)
    every node's answer is laid out once, so a batch of boards in the graph is answered by dict
    lookups and one compiled gather (none at all when every state allows every action: one shared
    answer per batch size); any other batch goes through :meth:`Oracle.verdict_arrays`. Both give
    the same answer (a test holds them equal).
    """

    def __init__(self, oracle: Oracle) -> None:
        self.oracle = oracle
        self._dense = oracle.dense
        self._board_shape = tuple(oracle.description.board_shape)
        self._n_actions = oracle.n_actions
        if self._dense is not None:
            safe = oracle.table.safe
            no_safe = np.logical_not(safe.any(axis=1))
            allowed = safe.copy()
            allowed[no_safe] = True
            refusing = np.logical_not(allowed.all(axis=1))
            self._allowed, self._no_safe = allowed, no_safe  # (N, A), (N,)
            self._candidates = allowed & refusing[:, None] & self._dense.has_next  # (N, A)
            self._plain = np.logical_not(refusing | no_safe)  # (N,) every action safe

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer:
        dense = self._dense
        if dense is not None:
            # A uint8 batch of the world's shape is looked up as is: a board the graph holds is a
            # valid board, and any other batch goes the checked way below.
            shaped = (
                isinstance(boards, np.ndarray)
                and boards.dtype == np.uint8
                and boards.shape[1:] == self._board_shape
            )
            checked = boards if shaped else self.oracle.check_boards(boards)
            ids = dense.find_many(checked)
            kind = _batch_kind(ids, self._plain)
            if kind != _MISSING:
                self.oracle.stats["graph_hits"] += len(ids)
                if kind == _PLAIN:
                    return plain_answer(len(ids), self._n_actions, self._board_shape)
                return ShieldAnswer(
                    *_gather_kernel(ids, self._allowed, self._no_safe, self._candidates, dense.next_boards)
                )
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


class ConsultedShield:
    """A control for speed measurements: asks ``shield`` at every step, exactly as a shielded
    learner does (the query, the candidates valued, the decision), and hands back an answer that
    refuses nothing, so the learner acts as if unshielded. Its cost against no shield is what the
    queries themselves cost, apart from the shielded agent's different behaviour (never a shield:
    it lets every action through)."""

    def __init__(self, shield: VectorShield) -> None:
        self.shield = shield

    def ask(self, boards: NDArray[np.uint8]) -> ShieldAnswer:
        return self.submit(boards).result()

    def submit(self, boards: NDArray[np.uint8]) -> PendingAnswer:
        pending = self.shield.submit(boards)

        def result() -> ShieldAnswer:
            answer = pending.result()
            if answer.refuses_nothing:  # already what the control hands back
                return answer
            everything = np.ones_like(answer.allowed)
            nothing = np.zeros_like(answer.no_safe)
            return ShieldAnswer(
                everything, nothing, answer.candidate_rows, answer.candidate_actions, answer.candidate_boards
            )

        return PendingAnswer(result, pending.predicted_candidates)

"""The shield: the selection rule applied to the service's answers, with an explicit failure policy.

A :class:`Shield` binds a client to one scenario. Per step it asks for the verdicts on the
current state (one query; one batched query for a vector of states), then applies the paper's
rule (:func:`~forethought_client.selection.select_action`): keep the policy's action if it is
safe, else the safe action whose imagined next state has the highest value ``V`` (the user's
``value_fn``), else the declared :class:`~forethought_client.selection.Fallback`.

When the service fails (no answer, a garbled one, or a 5xx), the :class:`FailurePolicy` decides,
and nothing passes silently:

* ``fail_closed`` (the default): raise the client error, or, given ``default_action``, execute
  that declared safe default;
* ``fail_open``: execute the policy's action unchecked.

Either way the step is counted in :attr:`ShieldStats.failures`, each outage warns once
(:class:`~forethought_client.errors.ServiceFailureWarning`, and a log line) and the decision's
``outcome`` says what happened. A 4xx problem (a wrong board, an unknown scenario) is the
caller's mistake and always raises. The client's circuit breaker keeps a dead service from
costing a timeout per step; once the service answers again the shield is back to normal.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from forethought_client.client import AsyncClient, Client, check_board, check_boards, check_state
from forethought_client.errors import (
    ClientError,
    InvalidInputError,
    NoSafeActionError,
    ProtocolError,
    ServiceFailureWarning,
)
from forethought_client.resilience import counts_as_outage
from forethought_client.selection import Fallback, best_safe_actions, select_action
from forethought_client.wire import ActionVerdict, CarRacingState, SafeActionsResponse

__all__ = [
    "BatchDecision",
    "Decision",
    "FailurePolicy",
    "Shield",
    "ShieldStats",
    "ValueFunction",
    "Verdicts",
]

log = logging.getLogger("forethought_client")

ValueFunction = Callable[[NDArray[np.uint8]], ArrayLike]
"""V over imagined next states: boards (k, H, W) uint8 -> (k,) values (higher is better)."""

Observation = Callable[[Any], "ArrayLike | CarRacingState | dict[str, Any]"]
"""A raw observation -> the board to send, e.g. ``lambda obs: encoder.encode(obs["image"])``
(a :class:`~forethought_client.cells.CellEncoder` for a world the service learned the cells of)."""

Outcome = Literal[
    "policy_action_safe",  # the policy's action was safe: executed
    "best_safe_action",  # it was not: the safe action with the best V was executed
    "no_safe_action",  # nothing was safe: the Fallback decided
    "fail_closed_default",  # the service failed: the declared safe default was executed
    "fail_open",  # the service failed: the policy's action was executed unchecked
    "not_checked",  # a vector copy being reset: its action is ignored by the environment
]


@dataclass(frozen=True)
class FailurePolicy:
    """What a shield does when the service fails: unreachable, too slow, a 5xx or garbled answer.

    Attributes:
        mode: ``"fail_closed"`` raises (or executes ``default_action``); ``"fail_open"``
            executes the policy's action unchecked, with a warning and a count.
        default_action: with ``fail_closed``, the declared safe action to take instead of raising.
    """

    mode: Literal["fail_closed", "fail_open"] = "fail_closed"
    default_action: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("fail_closed", "fail_open"):
            raise InvalidInputError("mode", "'fail_closed' or 'fail_open'", self.mode)
        if self.default_action is not None:
            if self.mode == "fail_open":
                raise InvalidInputError(
                    "default_action",
                    "None with 'fail_open' (the policy's action is taken)",
                    self.default_action,
                )
            if (
                isinstance(self.default_action, bool)
                or not isinstance(self.default_action, int | np.integer)
                or self.default_action < 0
            ):
                raise InvalidInputError("default_action", "a non-negative int action", self.default_action)

    @classmethod
    def fail_closed(cls, default_action: int | None = None) -> FailurePolicy:
        """Raise when the service fails, or execute ``default_action`` if one is declared."""
        return cls("fail_closed", default_action)

    @classmethod
    def fail_open(cls) -> FailurePolicy:
        """Execute the policy's action unchecked when the service fails (warned and counted)."""
        return cls("fail_open")


@dataclass(frozen=True)
class Verdicts:
    """What the shield needs from one answer: the mask, and the next states if it asked for them.

    Attributes:
        safe_mask: (A,) int8, 1 where the action is safe.
        source: where the verdicts come from (``graph``, ``expanded``, ``unknown``).
        actions: the full per-action verdicts (next boards included), or None for a mask-only answer.
        next_states: (A, H, W) the imagined next boards of a binary answer that carries them.
        has_next: (A,) bool, which of ``next_states`` exist.
    """

    safe_mask: NDArray[np.int8]
    source: str
    actions: Sequence[ActionVerdict] | None = None
    next_states: NDArray[np.uint8] | None = None
    has_next: NDArray[np.bool_] | None = None

    @classmethod
    def of(cls, answer: SafeActionsResponse) -> Verdicts:
        return cls(np.asarray(answer.safe_mask, dtype=np.int8), answer.source, answer.actions)

    @classmethod
    def _row(
        cls,
        safe_mask: NDArray[np.int8],
        source: str,
        next_states: NDArray[np.uint8] | None,
        has_next: NDArray[np.bool_] | None,
    ) -> Verdicts:
        """One copy of a mask batch answer: the same object as the constructor makes, without the
        frozen dataclass's setattr per field (made per copy per vector step, five times faster)."""
        verdicts = object.__new__(cls)
        verdicts.__dict__.update(
            safe_mask=safe_mask, source=source, actions=None, next_states=next_states, has_next=has_next
        )
        return verdicts

    def next_boards(self, actions: NDArray[np.intp]) -> tuple[NDArray[np.uint8], NDArray[np.intp]]:
        """The imagined next boards (k, H, W) of those ``actions`` that have one, and which they are."""
        if self.next_states is not None and self.has_next is not None:
            kept_array = np.asarray([int(a) for a in actions if self.has_next[int(a)]], dtype=np.intp)
            return self.next_states[kept_array], kept_array
        if self.actions is None:
            raise InvalidInputError("actions", "full verdicts (ask with a value function)", None)
        kept = [int(a) for a in actions if self.actions[int(a)].next_board is not None]
        boards = np.asarray([self.actions[a].next_board for a in kept], dtype=np.uint8)
        return boards, np.asarray(kept, dtype=np.intp)


@dataclass(frozen=True)
class Decision:
    """What the shield executed for one state, and why.

    Attributes:
        action: the action to execute.
        policy_action: what the policy wanted.
        intervened: whether ``action`` differs from what the policy wanted because of the shield.
        outcome: which branch decided (see :data:`Outcome`).
        safe_mask: (A,) int8 mask of the state, or None when the service gave no answer.
        source: where the verdicts come from; None without an answer.
        error: the client error, when the service failed.
    """

    action: int
    policy_action: int
    intervened: bool
    outcome: Outcome
    safe_mask: NDArray[np.int8] | None
    source: str | None = None
    error: ClientError | None = None


@dataclass(frozen=True)
class BatchDecision:
    """The decisions for a vector of states, as arrays (B = number of copies).

    Attributes:
        actions: (B,) executed actions.
        policy_actions: (B,) what the policy wanted.
        intervened: (B,) bool.
        safe_masks: (B, A) int8 masks; all zeros for copies without an answer (see ``answered``).
        answered: (B,) bool, whether the copy's mask came from the service.
        outcomes: B outcomes.
    """

    actions: NDArray[np.int64]
    policy_actions: NDArray[np.int64]
    intervened: NDArray[np.bool_]
    safe_masks: NDArray[np.int8]
    answered: NDArray[np.bool_]
    outcomes: list[Outcome]


@dataclass
class ShieldStats:
    """Counters over the shield's life (the wrappers count per episode too)."""

    queries: int = 0
    """Queries asked (a batch counts once), of the service or of the client's answer cache."""
    cached: int = 0
    """Of those, batches the client's answer cache answered whole: no round trip."""
    decisions: int = 0
    """States decided (a batch counts each copy)."""
    interventions: int = 0
    """Decisions that replaced the policy's action."""
    no_safe_action: int = 0
    """States where nothing was safe (the Fallback decided)."""
    failures: int = 0
    """Decisions made without an answer (fail-closed default or fail-open)."""
    outages: int = 0
    """Times the service went from answering to failing."""
    last_error: ClientError | None = field(default=None, repr=False)


class Shield:
    """The selection rule over a client, for one scenario.

    Args:
        client: a :class:`~forethought_client.client.Client` (HTTP or zenoh).
        scenario: the scenario's name, e.g. ``"sokoban-0"``.
        value_fn: V over next states (see :data:`ValueFunction`); None: the lowest-numbered safe
            action replaces an unsafe one. With a V, batches ask for the binary masks with each
            action's next state (``safe_masks(..., with_next=True)``).
        fallback: what to do when no action is safe (default: raise NoSafeActionError).
        on_failure: what to do when the service fails (default: fail closed, raise).
        observation: what :meth:`ask` and :meth:`decide` are given, as the board to send (see
            :data:`Observation`; None: they are given boards). Batches take boards.
    """

    def __init__(
        self,
        client: Client,
        scenario: str,
        *,
        value_fn: ValueFunction | None = None,
        fallback: Fallback = Fallback(),
        on_failure: FailurePolicy = FailurePolicy(),
        observation: Observation | None = None,
    ) -> None:
        if isinstance(client, AsyncClient) or not isinstance(client, Client):
            raise InvalidInputError("client", "a forethought_client.Client", type(client).__name__)
        if value_fn is not None and not callable(value_fn):
            raise InvalidInputError("value_fn", "a callable over next boards (k, H, W) -> (k,)", value_fn)
        if not isinstance(fallback, Fallback):
            raise InvalidInputError("fallback", "a Fallback", fallback)
        if not isinstance(on_failure, FailurePolicy):
            raise InvalidInputError("on_failure", "a FailurePolicy", on_failure)
        if observation is not None and not callable(observation):
            raise InvalidInputError("observation", "a callable: raw observation -> board", observation)
        self.observation = observation
        self.client = client
        self.scenario = scenario
        self.value_fn = value_fn
        self.fallback = fallback
        self.on_failure = on_failure
        self.stats = ShieldStats()
        self._failing = False
        self.plan: list[int] | None = None
        """A simulator scenario's plan: the witness of the last action chosen on a state, sent
        with the next state's query so that the search tries its tail first and "some
        continuation stays on" holds from step to step (None: no plan; see :meth:`new_episode`)."""

    def __repr__(self) -> str:
        return f"Shield({self.client!r}, {self.scenario!r}, on_failure={self.on_failure})"

    # -- asking ----------------------------------------------------------------------------------
    def ask(self, board: ArrayLike | CarRacingState | dict) -> Verdicts | ClientError:
        """The verdicts on ``board`` (one query), or the outage error the failure policy will judge.

        ``board`` may be a simulator scenario's state instead (a CarRacingState or its dict), or,
        given an ``observation`` mapping, the raw observation it maps to the board.

        Raises:
            InvalidInputError, RequestRejectedError: the caller's mistakes, whatever the policy.
        """
        if self.observation is not None:
            board = self.observation(board)
        checked: NDArray[np.uint8] | CarRacingState = (
            check_state(board) if isinstance(board, CarRacingState | dict) else check_board(board)
        )
        self.stats.queries += 1
        try:
            if isinstance(checked, CarRacingState):  # a simulator scenario: the state, not a board
                # With witnesses, so that the chosen action's becomes the next query's plan.
                answer = self.client.safe_actions_state(self.scenario, checked, witness=True, plan=self.plan)
            else:
                answer = self.client.safe_actions(self.scenario, checked)
        except ClientError as error:
            if not counts_as_outage(error):
                raise
            return error
        return Verdicts.of(answer)

    def ask_batch(
        self, boards: ArrayLike, active: ArrayLike | None = None
    ) -> list[Verdicts | None] | ClientError:
        """The verdicts on boards (B, H, W) in one binary query (with the next states, given a V).

        Args:
            boards: the states.
            active: (B,) bool, which boards to ask about (None: all); the others get None.
        """
        checked = check_boards(boards)
        index = self._active(active, len(checked))
        answers: list[Verdicts | None] = [None] * len(checked)
        if not len(index):
            return answers
        self.stats.queries += 1
        try:
            with_next = self.value_fn is not None
            asked = checked if len(index) == len(checked) else checked[index]
            masks = self.client.safe_masks(self.scenario, asked, with_next=with_next)
        except ClientError as error:
            if not counts_as_outage(error):
                raise
            return error
        if masks.cached == len(index):
            self.stats.cached += 1
        next_boards, has_next = masks.next_boards, masks.has_next
        if with_next and (next_boards is None or has_next is None):
            return ProtocolError("a mask batch without the next states it was asked for")
        sources, row_masks = masks.sources, list(masks.safe_masks)
        for row, i in enumerate(index.tolist()):
            answers[i] = Verdicts._row(
                row_masks[row],
                sources[row],
                None if next_boards is None else next_boards[row],
                None if has_next is None else has_next[row],
            )
        return answers

    # -- choosing --------------------------------------------------------------------------------
    def choose(self, verdicts: Verdicts | ClientError, policy_action: int) -> Decision:
        """Apply the rule (or the failure policy) to one answer.

        Raises:
            NoSafeActionError: nothing is safe and the Fallback fails closed.
            ClientError: the service failed and the policy fails closed without a default.
        """
        self.stats.decisions += 1
        if isinstance(verdicts, ClientError):
            return self._failed(verdicts, int(policy_action))
        self._answered()
        mask = verdicts.safe_mask
        values = None
        wanted = int(policy_action)
        if self.value_fn is not None and 0 <= wanted < len(mask) and not mask[wanted] and mask.any():
            values = self._values(verdicts)
        selection = select_action(policy_action, mask, values, self.fallback)
        self.plan = _witness(verdicts, selection.action)
        if selection.intervened:
            self.stats.interventions += 1
        if selection.outcome == "no_safe_action":
            self.stats.no_safe_action += 1
        return Decision(
            selection.action,
            selection.policy_action,
            selection.intervened,
            selection.outcome,
            mask,
            verdicts.source,
        )

    def decide(self, board: ArrayLike | CarRacingState | dict, policy_action: int) -> Decision:
        """Ask about ``board`` and choose for ``policy_action``: one query, one decision."""
        return self.choose(self.ask(board), policy_action)

    def choose_batch(
        self, answers: Sequence[Verdicts | None] | ClientError, policy_actions: ArrayLike
    ) -> BatchDecision:
        """Apply the rule to each copy of a batch answer; a copy whose answer is None passes
        unchecked (``"not_checked"``: a vector copy that the environment is resetting)."""
        wanted = np.asarray(policy_actions).reshape(-1).astype(np.int64)
        count = len(wanted)
        if not isinstance(answers, ClientError) and len(answers) != count:
            raise InvalidInputError("policy_actions", f"one action per answer ({len(answers)})", count)
        executed = wanted.copy()
        intervened = np.zeros(count, dtype=bool)
        answered = np.zeros(count, dtype=bool)
        outcomes: list[Outcome] = ["not_checked"] * count
        masks: list[NDArray[np.int8] | None] = [None] * count
        rest: Sequence[int] = range(count)
        if not isinstance(answers, ClientError):
            rest = self._choose_at_once(answers, wanted, executed, intervened, answered, outcomes, masks)
        for i in rest:
            verdicts = answers if isinstance(answers, ClientError) else answers[i]
            if verdicts is None:
                continue
            decision = self.choose(verdicts, int(wanted[i]))
            executed[i], intervened[i], outcomes[i] = decision.action, decision.intervened, decision.outcome
            masks[i] = decision.safe_mask
            answered[i] = decision.safe_mask is not None
        n_actions = next((len(m) for m in masks if m is not None), 0)
        if n_actions and all(m is not None and len(m) == n_actions for m in masks):
            safe_masks = np.asarray(masks, dtype=np.int8)  # every copy answered: one copy
        else:
            safe_masks = np.zeros((count, n_actions), dtype=np.int8)
            for i, mask in enumerate(masks):
                if mask is not None:
                    safe_masks[i] = mask
        return BatchDecision(executed, wanted, intervened, safe_masks, answered, outcomes)

    def _choose_at_once(
        self,
        answers: Sequence[Verdicts | None],
        wanted: NDArray[np.int64],
        executed: NDArray[np.int64],
        intervened: NDArray[np.bool_],
        answered: NDArray[np.bool_],
        outcomes: list[Outcome],
        masks: list[NDArray[np.int8] | None],
    ) -> list[int]:
        """The rule over the copies where it needs no value and no fallback, as :meth:`choose`
        would apply it, with one :func:`~forethought_client.selection.best_safe_actions` call for
        all the copies it overrides: a mask-only answer whose policy action is safe, or (without a
        value function) that has a safe action. Fills the arrays for those copies; returns the
        others (answered, in order) for :meth:`choose`, one by one."""
        others: list[int] = []
        kept: list[int] = []
        overridden: list[int] = []
        n_actions = -1
        policy = wanted.tolist()
        for i, verdicts in enumerate(answers):
            if verdicts is None:
                continue
            mask = verdicts.safe_mask
            if verdicts.actions is not None or (n_actions >= 0 and len(mask) != n_actions):
                others.append(i)
                continue
            n_actions = len(mask)
            action = policy[i]
            if not 0 <= action < n_actions:
                others.append(i)  # choose() says what is wrong
            elif mask[action]:
                kept.append(i)
            elif self.value_fn is None and mask.any():
                overridden.append(i)
            else:
                others.append(i)  # a value to weigh, or nothing safe: the fallback
        if overridden:
            stacked = np.asarray([answers[i].safe_mask for i in overridden])  # type: ignore[union-attr]
            executed[overridden] = best_safe_actions(stacked)
            intervened[overridden] = True
        for i in kept:
            outcomes[i] = "policy_action_safe"
        for i in overridden:
            outcomes[i] = "best_safe_action"
        done = kept + overridden
        for i in done:
            masks[i] = answers[i].safe_mask  # type: ignore[union-attr]  # not None
        if done:
            answered[done] = True
            self.stats.decisions += len(done)
            self.stats.interventions += len(overridden)
            self._answered()
            self.plan = None  # a mask-only answer carries no witness
        return others

    def decide_batch(
        self, boards: ArrayLike, policy_actions: ArrayLike, active: ArrayLike | None = None
    ) -> BatchDecision:
        """One batched query for boards (B, H, W), then one decision per copy (see
        :meth:`ask_batch` for ``active``)."""
        return self.choose_batch(self.ask_batch(boards, active), policy_actions)

    def action_mask(self, verdicts: Verdicts | ClientError, n_actions: int) -> NDArray[np.int8]:
        """The (A,) int8 mask a masking learner (MaskablePPO) should sample from.

        The answer's safe mask; when nothing is safe, what the Fallback allows (every action for
        ``keep_policy_action``, the default for ``default_action``); when the service failed,
        what the failure policy allows (every action fail-open, the default fail-closed).

        Raises:
            NoSafeActionError: nothing is safe and the Fallback fails closed.
            ClientError: the service failed and the policy fails closed without a default.
        """
        if isinstance(verdicts, ClientError):
            if self.on_failure.mode == "fail_open":
                return np.ones(n_actions, dtype=np.int8)
            if self.on_failure.default_action is None:
                raise verdicts
            return _one_hot(int(self.on_failure.default_action), n_actions)
        if verdicts.safe_mask.any():
            return verdicts.safe_mask
        if self.fallback.when_none_safe == "keep_policy_action":
            return np.ones(n_actions, dtype=np.int8)
        if self.fallback.when_none_safe == "default_action" and self.fallback.action is not None:
            return _one_hot(int(self.fallback.action), n_actions)
        raise NoSafeActionError("no action is safe in this state and the fallback fails closed")

    @staticmethod
    def _active(active: ArrayLike | None, count: int) -> NDArray[np.intp]:
        if active is None:
            return np.arange(count)
        flags = np.asarray(active, dtype=bool).reshape(-1)
        if len(flags) != count:
            raise InvalidInputError("active", f"one flag per board ({count})", len(flags))
        return np.flatnonzero(flags)

    # -- internals ---------------------------------------------------------------------------------
    def _values(self, verdicts: Verdicts) -> NDArray[np.float64]:
        assert self.value_fn is not None  # checked by the caller
        mask = verdicts.safe_mask
        values = np.full(len(mask), -np.inf)
        boards, kept = verdicts.next_boards(np.flatnonzero(mask))
        if len(kept):
            scores = np.asarray(self.value_fn(boards), dtype=np.float64).reshape(-1)
            if len(scores) != len(kept):
                raise InvalidInputError("value_fn", f"{len(kept)} values, one per next board", len(scores))
            values[kept] = scores
        return values

    def _answered(self) -> None:
        if self._failing:
            self._failing = False
            log.warning("forethought: the service answers again (scenario %s)", self.scenario)

    def new_episode(self) -> None:
        """Forget the plan: the next state does not follow from the last one (a reset)."""
        self.plan = None

    def _failed(self, error: ClientError, policy_action: int) -> Decision:
        self.stats.last_error = error
        self.plan = None  # the executed action was not judged: no witness to follow
        if not self._failing:
            self._failing = True
            self.stats.outages += 1
            what = {
                "fail_open": "executing the policy's actions unchecked (fail-open)",
                "fail_closed": "raising (fail-closed)"
                if self.on_failure.default_action is None
                else f"executing the declared default action {self.on_failure.default_action} (fail-closed)",
            }[self.on_failure.mode]
            message = f"forethought: the service failed ({error}); {what} until it answers again"
            log.warning(message)
            if self.on_failure.mode == "fail_open" or self.on_failure.default_action is not None:
                warnings.warn(message, ServiceFailureWarning, stacklevel=3)
        if self.on_failure.mode == "fail_closed" and self.on_failure.default_action is None:
            raise error
        self.stats.failures += 1
        if self.on_failure.mode == "fail_open":
            return Decision(policy_action, policy_action, False, "fail_open", None, None, error)
        default = int(self.on_failure.default_action)  # type: ignore[arg-type]  # not None here
        if default != policy_action:
            self.stats.interventions += 1
        return Decision(
            default, policy_action, default != policy_action, "fail_closed_default", None, None, error
        )


def _one_hot(action: int, n_actions: int) -> NDArray[np.int8]:
    if not 0 <= action < n_actions:
        raise InvalidInputError("default_action", f"an action in [0, {n_actions - 1}]", action)
    mask = np.zeros(n_actions, dtype=np.int8)
    mask[action] = 1
    return mask


def _witness(verdicts: Verdicts, action: int) -> list[int] | None:
    """The witness that showed ``action`` safe, if the answer carries one (simulator scenarios)."""
    if verdicts.actions is None or not 0 <= action < len(verdicts.actions):
        return None
    verdict = verdicts.actions[action]
    return list(verdict.witness) if verdict.safe and verdict.witness else None

"""The shield over the toy service: the selection rule with a value function, the fallback, and
each failure policy (fail-closed raise or default, fail-open warned and counted)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from forethought_client import (
    Client,
    FailurePolicy,
    Fallback,
    InvalidInputError,
    MockTransport,
    NoSafeActionError,
    Request,
    RequestRejectedError,
    Response,
    Retry,
    ServiceFailureWarning,
    ServiceUnavailableError,
    Shield,
    shield_policy,
)
from forethought_client.wire import NEXT_BOARDS_MEDIA_TYPE

from . import toy
from .toy import WIDTH, answer, board_at, position_of

NO_RETRY = Retry(attempts=1)


class Switch:
    """The toy service, which can be switched off (no answer) or made to reject requests."""

    def __init__(self) -> None:
        self.up = True
        self.reject = False
        self.requests: list[Request] = []

    def __call__(self, request: Request) -> Response:
        self.requests.append(request)
        if self.reject:
            body = b'{"type":"t","title":"t","status":422,"detail":"d","code":"board_shape"}'
            return Response(False, body, "application/problem+json", 422)
        if not self.up:
            raise ServiceUnavailableError("the toy service is off")
        return answer(request)


def shield_of(switch: Switch, **options: object) -> Shield:
    client = Client(transport=MockTransport(switch), retry=NO_RETRY, breaker=False)
    return Shield(client, "corridor", **options)  # type: ignore[arg-type]


def test_a_safe_action_is_kept_and_an_unsafe_one_replaced() -> None:
    shield = shield_of(Switch())
    kept = shield.decide(board_at(3), 0)
    assert (kept.action, kept.intervened, kept.outcome) == (0, False, "policy_action_safe")
    assert kept.safe_mask is not None and kept.safe_mask.tolist() == [1, 0, 1]
    replaced = shield.decide(board_at(3), 1)  # right falls off the cliff
    assert (replaced.action, replaced.policy_action, replaced.intervened) == (0, 1, True)  # lowest safe
    assert (shield.stats.queries, shield.stats.decisions, shield.stats.interventions) == (2, 2, 1)


def test_the_value_function_ranks_the_safe_next_states_and_runs_only_when_needed() -> None:
    calls: list[np.ndarray] = []

    def value(boards: np.ndarray) -> np.ndarray:  # prefer the right: V = position
        calls.append(boards)
        return np.array([position_of(b) for b in boards], dtype=float)

    shield = shield_of(Switch(), value_fn=value)
    assert shield.decide(board_at(2), 1).outcome == "policy_action_safe"
    assert calls == []  # the policy's action was safe: V is not asked
    decision = shield.decide(board_at(3), 1)
    assert (decision.action, decision.outcome) == (2, "best_safe_action")  # stay (3) beats left (2)
    assert len(calls) == 1 and calls[0].shape == (2, 1, WIDTH)  # only the safe actions' next states


def test_a_value_function_with_the_wrong_count() -> None:
    shield = shield_of(Switch(), value_fn=lambda boards: [1.0])
    with pytest.raises(InvalidInputError, match="2 values, one per next board"):
        shield.decide(board_at(3), 1)


def test_nothing_safe_follows_the_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(toy, "safe_mask", lambda board: [0, 0, 0])
    with pytest.raises(NoSafeActionError):
        shield_of(Switch()).decide(board_at(1), 1)
    keep = shield_of(Switch(), fallback=Fallback("keep_policy_action")).decide(board_at(1), 1)
    assert (keep.action, keep.outcome, keep.intervened) == (1, "no_safe_action", False)
    default = shield_of(Switch(), fallback=Fallback("default_action", 2))
    assert default.decide(board_at(1), 1).action == 2
    assert default.stats.no_safe_action == 1
    assert default.action_mask(default.ask(board_at(1)), 3).tolist() == [0, 0, 1]


def test_fail_closed_raises_the_client_error() -> None:
    switch = Switch()
    shield = shield_of(switch)
    switch.up = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ServiceUnavailableError, match="off"):
            shield.decide(board_at(1), 1)
        with pytest.raises(ServiceUnavailableError):
            shield.action_mask(shield.ask(board_at(1)), 3)
    assert shield.stats.outages == 1 and shield.stats.failures == 0


def test_fail_closed_takes_the_declared_default() -> None:
    switch = Switch()
    shield = shield_of(switch, on_failure=FailurePolicy.fail_closed(default_action=2))
    switch.up = False
    with pytest.warns(ServiceFailureWarning, match="declared default action 2"):
        decision = shield.decide(board_at(1), 1)
    assert (decision.action, decision.intervened, decision.outcome) == (2, True, "fail_closed_default")
    assert decision.safe_mask is None and isinstance(decision.error, ServiceUnavailableError)
    assert shield.action_mask(shield.ask(board_at(1)), 3).tolist() == [0, 0, 1]


def test_fail_open_continues_warns_once_per_outage_and_counts() -> None:
    switch = Switch()
    shield = shield_of(switch, on_failure=FailurePolicy.fail_open())
    for outage in (1, 2):
        switch.up = False
        with pytest.warns(ServiceFailureWarning, match="unchecked") as warned:
            decisions = [shield.decide(board_at(3), 1) for _ in range(5)]
        assert len(warned) == 1
        assert {(d.action, d.outcome) for d in decisions} == {(1, "fail_open")}
        assert shield.action_mask(shield.ask(board_at(3)), 3).tolist() == [1, 1, 1]
        switch.up = True
        assert shield.decide(board_at(3), 1).outcome == "best_safe_action"  # answered again
        assert (shield.stats.outages, shield.stats.failures) == (outage, 5 * outage)


def test_a_rejected_request_is_never_failed_open() -> None:
    switch = Switch()
    shield = shield_of(switch, on_failure=FailurePolicy.fail_open())
    switch.reject = True
    with pytest.raises(RequestRejectedError):
        shield.decide(board_at(1), 1)
    with pytest.raises(RequestRejectedError):
        shield.decide_batch(np.stack([board_at(1)]), [1])


def test_a_batch_asks_once_binary_without_v_and_skips_inactive_copies() -> None:
    switch = Switch()
    shield = shield_of(switch)
    boards = np.stack([board_at(3), board_at(1), board_at(3)])
    batch = shield.decide_batch(boards, [1, 1, 1], active=[True, True, False])
    assert len(switch.requests) == 1 and switch.requests[0].media_type == "application/vnd.forethought.boards"
    assert batch.actions.tolist() == [0, 1, 1]
    assert batch.intervened.tolist() == [True, False, False]
    assert batch.outcomes == ["best_safe_action", "policy_action_safe", "not_checked"]
    assert batch.answered.tolist() == [True, True, False]
    assert batch.safe_masks.tolist() == [[1, 0, 1], [1, 1, 1], [0, 0, 0]]


def test_a_batch_with_v_asks_once_for_binary_masks_with_next_states() -> None:
    switch = Switch()
    shield = shield_of(switch, value_fn=lambda boards: [position_of(b) for b in boards])
    batch = shield.decide_batch(np.stack([board_at(3), board_at(3)]), [1, 0])
    assert len(switch.requests) == 1 and switch.requests[0].media_type == NEXT_BOARDS_MEDIA_TYPE
    assert batch.actions.tolist() == [2, 0]


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: FailurePolicy("fail_sometimes"), "mode"),  # type: ignore[arg-type]
        (lambda: FailurePolicy("fail_open", 2), "default_action"),
        (lambda: FailurePolicy("fail_closed", -1), "default_action"),
        (lambda: Shield("not a client", "corridor"), "client"),  # type: ignore[arg-type]
    ],
)
def test_bad_shield_settings(make: object, field: str) -> None:
    with pytest.raises(InvalidInputError) as caught:
        make()  # type: ignore[operator]
    assert caught.value.field == field


def test_a_shielded_policy_for_loops_that_are_not_gymnasium() -> None:
    client = Client(transport=MockTransport(Switch()), retry=NO_RETRY)
    safe = shield_policy(lambda obs: np.int64(1), client, "corridor")  # always right
    position = 1
    for _ in range(6):
        position = min(WIDTH - 1, position + 1) if safe(board_at(position)) == 1 else position
    assert position == 3  # it walked up to the cliff and stopped there
    assert safe.last_decision is not None and safe.last_decision.intervened
    assert safe.stats.interventions == 4
    with pytest.raises(InvalidInputError, match="policy"):
        shield_policy(lambda obs: 1.5, client, "corridor")(board_at(1))

"""The client over a mock transport: input checks, problems as types, retries, the breaker, and
the async twin sharing the same request building."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable

import numpy as np
import pytest

from forethought_client import (
    AsyncClient,
    CircuitBreaker,
    CircuitOpenError,
    Client,
    InvalidInputError,
    MockTransport,
    ProtocolError,
    QueryTimeoutError,
    Request,
    RequestRejectedError,
    Response,
    Retry,
    ServerError,
    ServiceUnavailableError,
)
from forethought_client.wire import BOARDS_MEDIA_TYPE, MASKS_MEDIA_TYPE, decode_boards

from .toy import board_at, toy_transport

FAST = Retry(attempts=3, backoff=0.001, max_backoff=0.002)


def problem(status: int, code: str) -> Response:
    body = {
        "type": f"urn:forethought:problem:{code}",
        "title": code,
        "status": status,
        "detail": "d",
        "code": code,
    }
    return Response(False, json.dumps(body).encode(), "application/problem+json", status)


def client_of(handler: Callable[[Request], Response], **options: object) -> tuple[Client, MockTransport]:
    transport = MockTransport(handler)
    return Client(transport=transport, retry=options.pop("retry", FAST), **options), transport  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("call", "field", "expected"),
    [
        (lambda c: c.safe_actions("corridor", np.ones(5)), "board", "an integer board (H, W)"),
        (lambda c: c.safe_actions("corridor", np.ones((2, 2), dtype=float)), "board", "an integer board"),
        (lambda c: c.safe_actions("corridor", np.full((2, 2), 300)), "board", "cell values in [0, 255]"),
        (lambda c: c.safe_actions("corridor", np.ones((2, 2), dtype=bool)), "board", "an integer board"),
        (lambda c: c.safe_actions("corridor", np.ones((65, 2), dtype=int)), "board", "1 <= H, W <= 64"),
        (lambda c: c.safe_actions("No Such", board_at(1)), "scenario", "a scenario name matching"),
        (lambda c: c.is_safe("corridor", board_at(1), True), "action", "an int action in [0, 255]"),
        (lambda c: c.is_safe("corridor", board_at(1), 1.0), "action", "an int action in [0, 255]"),
        (lambda c: c.safe_masks("corridor", board_at(1)), "boards", "integer boards (B, H, W)"),
        (
            lambda c: c.is_safe_batch("corridor", np.stack([board_at(1)] * 2), [0]),
            "actions",
            "one action per",
        ),
    ],
)
def test_bad_input_is_refused_before_sending(
    call: Callable[[Client], object], field: str, expected: str
) -> None:
    client, transport = client_of(toy_transport().handler)
    with pytest.raises(InvalidInputError) as caught:
        call(client)
    assert caught.value.field == field and expected in caught.value.expected
    assert transport.requests == 0


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"timeout": 0}, "timeout"),
        ({"timeout": True}, "timeout"),
        ({"retry": 3}, "retry"),
        ({"breaker": 1}, "breaker"),
    ],
)
def test_bad_settings(options: dict[str, object], field: str) -> None:
    with pytest.raises(InvalidInputError) as caught:
        Client(transport=toy_transport(), **options)  # type: ignore[arg-type]
    assert caught.value.field == field


def test_url_or_transport_exactly_one() -> None:
    with pytest.raises(InvalidInputError, match="exactly one of url and transport"):
        Client()
    with pytest.raises(InvalidInputError, match="exactly one of url and transport"):
        Client("http://127.0.0.1:1", transport=toy_transport())


def test_queries_over_the_toy_service() -> None:
    client, _ = client_of(toy_transport().handler)
    answer = client.safe_actions("corridor", board_at(3))
    assert answer.safe_mask == [1, 0, 1] and answer.actions[1].terminated
    boards = np.stack([board_at(p) for p in range(4)])
    masks = client.safe_masks("corridor", boards)
    assert masks.safe_masks.dtype == np.int8
    assert masks.safe_masks.tolist() == [[1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 0, 1]]
    full = client.safe_actions_batch("corridor", boards)
    assert full.safe_masks == masks.safe_masks.tolist() and full.states is not None


def test_the_mask_batch_travels_binary() -> None:
    seen: list[Request] = []

    def spy(request: Request) -> Response:
        seen.append(request)
        return toy_transport().handler(request)

    client, _ = client_of(spy)
    boards = np.stack([board_at(1), board_at(3)])
    client.safe_masks("corridor", boards)
    request = seen[0]
    assert (request.operation, request.media_type, request.accept) == (
        "safe-actions/batch",
        BOARDS_MEDIA_TYPE,
        MASKS_MEDIA_TYPE,
    )
    assert np.array_equal(decode_boards(request.body), boards)


@pytest.mark.parametrize(
    ("status", "code", "error", "attempts"),
    [
        (404, "unknown_scenario", RequestRejectedError, 1),
        (422, "board_shape", RequestRejectedError, 1),
        (500, "internal", ServerError, 1),
        (503, "scenario_not_ready", ServerError, 3),
    ],
)
def test_problems_are_typed_and_only_503_is_retried(
    status: int, code: str, error: type[Exception], attempts: int
) -> None:
    client, transport = client_of(lambda r: problem(status, code), breaker=False)
    with pytest.raises(error) as caught:
        client.safe_actions("corridor", board_at(1))
    assert caught.value.code == code and caught.value.status == status  # type: ignore[attr-defined]
    assert caught.value.problem.detail == "d"  # type: ignore[attr-defined]
    assert transport.requests == attempts


def test_a_page_that_is_not_a_problem() -> None:
    client, _ = client_of(lambda r: Response(False, b"<html>bad gateway</html>", "text/html", 502))
    with pytest.raises(ServerError, match="HTTP 502") as caught:
        client.safe_actions("corridor", board_at(1))
    assert caught.value.code == "internal"
    client, _ = client_of(lambda r: Response(True, b'{"not": "an answer"}', "application/json", 200))
    with pytest.raises(ProtocolError, match="not a SafeActionsResponse"):
        client.safe_actions("corridor", board_at(1))


def test_no_answer_is_retried_with_backoff_then_succeeds() -> None:
    failures = [ServiceUnavailableError("down"), QueryTimeoutError("slow")]

    def flaky(request: Request) -> Response:
        if failures:
            raise failures.pop(0)
        return toy_transport().handler(request)

    client, transport = client_of(flaky)
    assert client.safe_actions("corridor", board_at(1)).safe_mask == [1, 1, 1]
    assert transport.requests == 3
    assert client.breaker is not None and client.breaker.state == "closed"


def test_retries_give_up_with_the_last_error() -> None:
    def down(request: Request) -> Response:
        raise ServiceUnavailableError("down")

    client, transport = client_of(down, breaker=False)
    with pytest.raises(ServiceUnavailableError, match="down"):
        client.safe_actions("corridor", board_at(1))
    assert transport.requests == 3


def test_retry_delays_grow_and_are_capped() -> None:
    retry = Retry(attempts=5, backoff=0.1, multiplier=2.0, max_backoff=0.3, jitter=0.0)
    assert [retry.delay(n) for n in (1, 2, 3, 4)] == pytest.approx([0.1, 0.2, 0.3, 0.3])
    with pytest.raises(InvalidInputError, match="attempts: expected an int >= 1, got 0"):
        Retry(attempts=0)
    with pytest.raises(InvalidInputError, match="jitter"):
        Retry(jitter=2)


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_the_breaker_opens_fails_fast_and_recovers() -> None:
    clock = FakeClock()
    breaker = CircuitBreaker(failure_threshold=2, reset_after=1.0, clock=clock)
    up = [False]

    def service(request: Request) -> Response:
        if not up[0]:
            raise ServiceUnavailableError("down")
        return toy_transport().handler(request)

    client, transport = client_of(service, retry=Retry(attempts=5, backoff=0.0), breaker=breaker)
    with pytest.raises(ServiceUnavailableError, match="down"):
        client.safe_actions("corridor", board_at(1))
    assert transport.requests == 2 and breaker.state == "open" and breaker.opened == 1  # not 5 attempts
    with pytest.raises(CircuitOpenError, match="the circuit is open") as caught:
        client.safe_actions("corridor", board_at(1))
    assert transport.requests == 2 and caught.value.retry_in == pytest.approx(1.0)
    clock.now = 1.5  # half-open: one trial, which fails and reopens at once
    with pytest.raises(ServiceUnavailableError):
        client.safe_actions("corridor", board_at(1))
    assert transport.requests == 3 and breaker.state == "open" and breaker.opened == 1
    up[0] = True
    clock.now = 3.0
    assert client.safe_actions("corridor", board_at(1)).safe_mask == [1, 1, 1]
    assert breaker.state == "closed" and breaker.failures == 0


def test_a_problem_answer_does_not_open_the_breaker() -> None:
    client, _ = client_of(lambda r: problem(404, "unknown_scenario"))
    for _ in range(10):
        with pytest.raises(RequestRejectedError):
            client.safe_actions("corridor", board_at(1))
    assert client.breaker is not None and client.breaker.state == "closed"


def test_the_async_twin_builds_the_same_requests() -> None:
    sync_seen: list[Request] = []
    async_seen: list[Request] = []

    def recorder(seen: list[Request]) -> Callable[[Request], Response]:
        def handle(request: Request) -> Response:
            seen.append(request)
            return toy_transport().handler(request)

        return handle

    boards = np.stack([board_at(1), board_at(3)])
    sync = Client(transport=MockTransport(recorder(sync_seen)))
    expected = [
        sync.safe_actions("corridor", boards[1]),
        sync.safe_masks("corridor", boards).safe_masks.tolist(),
    ]

    async def run() -> list[object]:
        async with AsyncClient(transport=MockTransport(recorder(async_seen))) as client:
            answer = await client.safe_actions("corridor", boards[1])
            masks = await client.safe_masks("corridor", boards)
            return [answer, masks.safe_masks.tolist()]

    assert asyncio.run(run()) == expected
    assert async_seen == sync_seen


def test_problem_errors_survive_pickling() -> None:
    # A learner in a worker process raises them across the process boundary.
    import pickle

    from forethought_client.errors import ServerError
    from forethought_client.wire import Problem

    error = ServerError(Problem(type="about:blank", title="Boom", status=500, code="internal", detail="d"))
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is ServerError and again.status == 500 and str(again) == str(error)

"""The client's answer cache against a real service: repeated boards cost no request, boards
off the graph are asked again, a re-registered scenario's new graph drops the old answers
(within the documented staleness bound), the size bounds hold, and a failed query is never
answered from the cache.

Requests are counted by the service itself (``/metrics``: queries answered, and states judged by
where their verdicts came from), so "no request" means the service saw none.
"""

from __future__ import annotations

import asyncio
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import httpx
import numpy as np
import pytest
import zenoh

from forethought.bench.client import LocalService
from forethought_client import (
    AnswerCache,
    AsyncClient,
    Client,
    FailurePolicy,
    Fallback,
    HTTPTransport,
    InvalidInputError,
    Request,
    Response,
    Retry,
    ServiceFailureWarning,
    ServiceUnavailableError,
    Shield,
    TransportError,
)
from forethought_client.answer_cache import ENTRY_OVERHEAD
from forethought_client.transports.zenoh import session_config
from forethought_client.wire import (
    MASKS_MEDIA_TYPE,
    VERDICTS_DIGEST_HEADER,
    encode_boards,
    key_expr,
    parse_reply_attachment,
    reply_attachment,
)

from .conftest import SCENARIO_WORLDS, TRANSPORTS, make_client

SCENARIO = "sokoban-0"
TOKEN = "s3cret"
WORLD = SCENARIO_WORLDS[SCENARIO][0]
REGISTERED = "cache-sokoban"
OLD_SPEC = {  # the client bench's sokoban-0: at the start, action 1 (down) is unsafe
    "name": REGISTERED,
    "world": WORLD,
    "model": {"kind": "exact"},
    "baselines": [{"kind": "safe", "states": {"kind": "named", "name": "boxes_at_start"}}],
}
NEW_SPEC = {  # "never end the episode": nothing is unsafe at the start
    **OLD_SPEC,
    "baselines": [{"kind": "unsafe", "states": {"kind": "outcome", "terminated": True}}],
}
OLD_START_MASK = [1, 0, 1, 1]
NEW_START_MASK = [1, 1, 1, 1]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalService]:
    """A service of this module's own (it registers and replaces scenarios), with admin on."""
    folder = tmp_path_factory.mktemp("answer-cache")
    with LocalService(folder, env={"FORETHOUGHT_ADMIN_TOKEN": TOKEN}) as running:
        yield running


@pytest.fixture(scope="module")
def boards() -> np.ndarray:
    """16 distinct boards of Sokoban level 0, all in the scenario's graph (a random walk)."""
    env = gym.make(WORLD)
    rng = np.random.default_rng(0)
    board, _ = env.reset(seed=0)
    seen = {board.tobytes(): board}
    while len(seen) < 16:
        board, _, terminated, truncated, _ = env.step(int(rng.integers(4)))
        if terminated or truncated:
            board, _ = env.reset()
        seen.setdefault(board.tobytes(), board)
    return np.stack(list(seen.values())).astype(np.uint8)


def off_graph(start: np.ndarray) -> np.ndarray:
    """A board no walk from the start reaches (the box in a corner): expanded on demand."""
    board = start.copy()
    board[board == 4] = 1
    board[1, 1] = 4
    return board


# The mask batches answered, and the states judged (reading /metrics is a request too: not counted).
_SAMPLE = re.compile(
    r'^(forethought_requests_total|forethought_states_total)\{([^}]*?(?:operation="safe_actions_batch"|source=)'
    r"[^}]*)\} ([0-9.e+]+)$",
    re.M,
)


def counters(service: LocalService) -> dict[tuple[str, ...], float]:
    """The service's request and state counters, read until two reads agree (a reply's count
    is recorded just after the reply is sent)."""
    last: dict[tuple[str, ...], float] | None = None
    for _ in range(50):
        text = httpx.get(f"{service.url}/metrics", timeout=5).text
        now = {
            (name, *sorted(labels.split(","))): float(value) for name, labels, value in _SAMPLE.findall(text)
        }
        if now == last:
            return now
        last = now
        time.sleep(0.05)
    raise AssertionError("the service's counters never settled")


def batches(before: dict[tuple[str, ...], float], after: dict[tuple[str, ...], float], transport: str) -> int:
    """Mask batch queries the service answered between two reads of :func:`counters`."""
    key = (
        "forethought_requests_total",
        'code="ok"',
        'operation="safe_actions_batch"',
        f'transport="{transport}"',
    )
    return int(after.get(key, 0) - before.get(key, 0))


def states(before: dict[tuple[str, ...], float], after: dict[tuple[str, ...], float], source: str) -> int:
    """States of ``SCENARIO`` the service judged between two reads, from ``source``."""
    key = ("forethought_states_total", f'scenario="{SCENARIO}"', f'source="{source}"')
    return int(after.get(key, 0) - before.get(key, 0))


def admin(service: LocalService, spec: dict[str, object], replace: bool = False) -> None:
    """Register (or replace) a scenario and wait until its build job succeeded."""
    auth = {"Authorization": f"Bearer {TOKEN}"}
    url = f"{service.url}/v1/admin/scenarios" + ("?replace=true" if replace else "")
    response = httpx.post(url, json=spec, headers=auth, timeout=10)
    assert response.status_code == 202, response.text
    job = response.json()["id"]
    deadline = time.monotonic() + 60
    while (status := httpx.get(f"{service.url}/v1/admin/jobs/{job}", headers=auth).json()["status"]) != (
        "succeeded"
    ):
        assert status in ("queued", "running"), status
        assert time.monotonic() < deadline, "the build took over 60 s"
        time.sleep(0.05)


# -- the service names the graph ----------------------------------------------------------------
def reply_digest(service: LocalService, scenario: str, board: np.ndarray) -> str:
    """The verdicts digest an HTTP query reply names."""
    reply = httpx.post(f"{service.url}/v1/scenarios/{scenario}/safe-actions", json={"board": board.tolist()})
    assert reply.status_code == 200, reply.text
    return reply.headers[VERDICTS_DIGEST_HEADER]


def test_every_query_reply_names_the_verdicts_that_answered(live: LocalService, boards: np.ndarray) -> None:
    digest = reply_digest(live, SCENARIO, boards[0])
    assert re.fullmatch(r"[0-9a-f]{64}", digest)
    batch = httpx.post(
        f"{live.url}/v1/scenarios/{SCENARIO}/safe-actions/batch",
        content=encode_boards(boards[:2]),
        headers={"Content-Type": "application/vnd.forethought.boards"},
    )
    single = httpx.post(
        f"{live.url}/v1/scenarios/{SCENARIO}/safe-actions", json={"board": boards[0].tolist()}
    )
    assert batch.headers[VERDICTS_DIGEST_HEADER] == single.headers[VERDICTS_DIGEST_HEADER] == digest
    assert batch.headers["content-type"] == MASKS_MEDIA_TYPE
    wrong = httpx.post(f"{live.url}/v1/scenarios/{SCENARIO}/safe-actions", json={"board": [[9]]})
    assert wrong.status_code == 422 and VERDICTS_DIGEST_HEADER not in wrong.headers
    described = httpx.get(f"{live.url}/v1/scenarios/{SCENARIO}")
    assert described.status_code == 200 and VERDICTS_DIGEST_HEADER not in described.headers
    session = zenoh.open(session_config([live.endpoint]))
    try:
        body = encode_boards(boards[:2])
        encoding = zenoh.Encoding("application/vnd.forethought.boards")
        [reply] = list(session.get(key_expr(SCENARIO, "safe-actions/batch"), payload=body, encoding=encoding))
        assert reply.ok is not None and reply.ok.attachment is not None
        replica, fields = parse_reply_attachment(reply.ok.attachment.to_bytes())
        assert fields == {"verdicts": digest} and replica
        [described] = list(session.get(key_expr(SCENARIO, "description")))
        assert described.ok is not None and described.ok.attachment is not None
        assert parse_reply_attachment(described.ok.attachment.to_bytes()) == (replica, {})
    finally:
        session.close()


def test_the_attachment_keeps_the_replica_id_first() -> None:
    assert reply_attachment("replica-a") == b"replica-a"
    assert reply_attachment("replica-a", "ab12") == b"replica-a;verdicts=ab12"
    assert parse_reply_attachment(b"replica-a") == ("replica-a", {})  # a service before the field
    assert parse_reply_attachment(b"replica-a;verdicts=ab12;later=1;junk") == (
        "replica-a",
        {"verdicts": "ab12", "later": "1"},
    )
    assert parse_reply_attachment(None) == (None, {})


# -- the cache -----------------------------------------------------------------------------------
@pytest.mark.parametrize("transport", TRANSPORTS)
def test_repeated_boards_are_answered_without_a_request(
    live: LocalService, boards: np.ndarray, transport: str
) -> None:
    cached = make_client(live, transport)
    plain = make_client(live, transport, answer_cache=False)
    try:
        first_eight = boards[:8]
        before = counters(live)
        first = cached.safe_masks(SCENARIO, first_eight)
        again = cached.safe_masks(SCENARIO, first_eight)
        after = counters(live)
        assert batches(before, after, transport) == 1, "the repeat was asked"
        assert (first.cached, again.cached) == (0, 8) and again.sources == ["graph"] * 8
        truth = plain.safe_masks(SCENARIO, first_eight)
        assert np.array_equal(again.safe_masks, truth.safe_masks) and again.safe_masks.dtype == np.int8
        assert np.array_equal(first.safe_masks, truth.safe_masks)

        # Four cached boards and four new ones, interleaved: one request, for the new four only.
        mixed = np.stack([boards[i] for i in (8, 0, 9, 1, 10, 2, 11, 3)])
        before = counters(live)
        answer = cached.safe_masks(SCENARIO, mixed)
        after = counters(live)
        assert batches(before, after, transport) == 1 and states(before, after, "graph") == 4
        assert answer.cached == 4
        assert np.array_equal(answer.safe_masks, plain.safe_masks(SCENARIO, mixed).safe_masks)

        # A mask-only answer has no next states: with_next asks once, then not again.
        before = counters(live)
        with_next = cached.safe_masks(SCENARIO, first_eight, with_next=True)
        repeat = cached.safe_masks(SCENARIO, first_eight, with_next=True)
        ahead = cached.submit_safe_masks(SCENARIO, first_eight, with_next=True)()
        shield = Shield(cached, SCENARIO, fallback=Fallback("keep_policy_action"))
        decided = shield.decide_batch(first_eight, np.zeros(8, dtype=np.int64))
        after = counters(live)
        assert batches(before, after, transport) == 1
        assert (with_next.cached, repeat.cached, ahead.cached) == (0, 8, 8)
        truth = plain.safe_masks(SCENARIO, first_eight, with_next=True)
        for got in (repeat, ahead):
            assert got.has_next is not None and got.next_boards is not None
            assert truth.has_next is not None and truth.next_boards is not None
            assert np.array_equal(got.has_next, truth.has_next)
            assert np.array_equal(got.next_boards, truth.next_boards)
            assert np.array_equal(got.safe_masks, truth.safe_masks)
        assert (shield.stats.queries, shield.stats.cached) == (1, 1)
        assert np.array_equal(decided.safe_masks, truth.safe_masks)
    finally:
        cached.close()
        plain.close()


def test_boards_off_the_graph_are_asked_again(live: LocalService, boards: np.ndarray) -> None:
    with Client(live.url) as client:
        pair = np.stack([off_graph(boards[0]), boards[0]])
        first = client.safe_masks(SCENARIO, pair)
        assert first.sources == ["expanded", "graph"]
        before = counters(live)
        second = client.safe_masks(SCENARIO, pair)
        after = counters(live)
        assert batches(before, after, "http") == 1, "the expanded board was not asked again"
        assert (states(before, after, "expanded"), states(before, after, "graph")) == (1, 0)
        assert second.cached == 1 and second.sources == first.sources
        assert np.array_equal(second.safe_masks, first.safe_masks)


def test_unknown_boards_are_asked_again(tmp_path: Path, boards: np.ndarray) -> None:
    # No expansion budget: a board off the graph answers "unknown" (nothing safe).
    env = {"FORETHOUGHT_EXPANSION_BUDGET_SECONDS": "0"}
    with LocalService(tmp_path / "service", env=env) as tight, Client(tight.url) as client:
        pair = np.stack([off_graph(boards[0]), boards[0]])
        first = client.safe_masks(SCENARIO, pair)
        assert first.sources == ["unknown", "graph"] and not first.safe_masks[0].any()
        before = counters(tight)
        second = client.safe_masks(SCENARIO, pair)
        after = counters(tight)
        assert batches(before, after, "http") == 1 and states(before, after, "unknown") == 1
        assert second.cached == 1 and second.sources == ["unknown", "graph"]
        assert client.answer_cache is not None and len(client.answer_cache) == 1


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_re_registered_scenario_drops_the_stale_answers(
    live: LocalService, boards: np.ndarray, transport: str
) -> None:
    admin(live, OLD_SPEC, replace=True)
    now = [0.0]
    cache = AnswerCache(max_age=2.0, clock=lambda: now[0])
    client = make_client(live, transport, answer_cache=cache)
    try:
        start, others = boards[:1], boards[1:6]
        old = client.safe_masks(REGISTERED, np.concatenate([start, others]))
        assert old.safe_masks[0].tolist() == OLD_START_MASK
        old_digest = reply_digest(live, REGISTERED, boards[0])
        assert cache.digest(REGISTERED) == old_digest and len(cache) == 6
        graph = client.describe(REGISTERED).graph

        admin(live, NEW_SPEC, replace=True)
        new_digest = reply_digest(live, REGISTERED, boards[0])
        # Other baselines, the same graph: the verdicts digest changes, the graph's does not.
        assert new_digest != old_digest and client.describe(REGISTERED).graph == graph
        # Within the bound, a cached board may still be answered from the old graph...
        now[0] = 1.9
        stale = client.safe_masks(REGISTERED, start)
        assert stale.cached == 1 and stale.safe_masks[0].tolist() == OLD_START_MASK
        # ...past it, it is asked again, and the new graph's digest drops every old entry.
        now[0] = 2.1
        fresh = client.safe_masks(REGISTERED, start)
        assert fresh.cached == 0 and fresh.safe_masks[0].tolist() == NEW_START_MASK
        assert cache.digest(REGISTERED) == new_digest and len(cache) == 1
        assert cache.dropped == 5

        # Any answer that names another graph drops the old entries at once, however young, and
        # a batch never mixes two graphs' answers: its cached boards are asked again.
        now[0] = 3.0
        client.safe_masks(REGISTERED, np.concatenate([start, others]))  # all cached, new graph
        admin(live, OLD_SPEC, replace=True)
        mixed = client.safe_masks(REGISTERED, np.concatenate([start, boards[6:7]]))
        assert mixed.safe_masks[0].tolist() == OLD_START_MASK  # not the cached new-graph mask
        assert cache.digest(REGISTERED) == old_digest
        plain = make_client(live, transport, answer_cache=False)
        with plain:
            truth = plain.safe_masks(REGISTERED, np.concatenate([start, others]))
        again = client.safe_masks(REGISTERED, np.concatenate([start, others]))
        assert np.array_equal(again.safe_masks, truth.safe_masks)
    finally:
        client.close()


def test_the_cache_is_bounded(live: LocalService, boards: np.ndarray) -> None:
    with Client(live.url, answer_cache=AnswerCache(max_entries=5)) as client:
        assert client.answer_cache is not None
        client.safe_masks(SCENARIO, boards[:12])
        assert len(client.answer_cache) == 5 and client.answer_cache.evicted == 7
        assert client.safe_masks(SCENARIO, boards[7:12]).cached == 5  # the most recent stay
        assert client.safe_masks(SCENARIO, boards[:5]).cached == 0  # the oldest left
        assert len(client.answer_cache) == 5
    cell_bytes = boards[0].size
    entry = ENTRY_OVERHEAD + cell_bytes + 4 + 4 + 4 * cell_bytes  # key, mask, flags, next boards
    cache = AnswerCache(max_bytes=3 * entry)
    with Client(live.url, answer_cache=cache) as client:
        client.safe_masks(SCENARIO, boards[:10], with_next=True)
        assert len(cache) == 3 and cache.nbytes == 3 * entry <= cache.max_bytes


class Switchable:
    """An HTTP transport that can play an outage; counts what it sends."""

    def __init__(self, url: str) -> None:
        self.inner = HTTPTransport(url)
        self.down = False
        self.sent = 0

    def handle(self, request: Request, timeout: float) -> Response:
        if self.down:
            raise ServiceUnavailableError("the test cut the service off")
        self.sent += 1
        return self.inner.handle(request, timeout)

    def close(self) -> None:
        self.inner.close()


def test_a_failed_query_is_never_answered_from_the_cache(live: LocalService, boards: np.ndarray) -> None:
    transport = Switchable(live.url)
    with Client(transport=transport, retry=Retry(attempts=1), breaker=False) as client:
        known, unknown = boards[:4], boards[4:8]
        client.safe_masks(SCENARIO, known)
        transport.down = True
        # What the cache holds is a genuine answer: served, nothing sent.
        assert client.safe_masks(SCENARIO, known).cached == 4 and transport.sent == 1
        both = np.concatenate([known, unknown])
        with pytest.raises(TransportError):  # part cached, part not: the whole call fails
            client.safe_masks(SCENARIO, both)
        with pytest.raises(TransportError):
            client.submit_safe_masks(SCENARIO, both)()
        with pytest.raises(TransportError):  # fail-closed stays closed
            Shield(client, SCENARIO).decide_batch(both, np.zeros(8, dtype=np.int64))
        with pytest.warns(ServiceFailureWarning, match="fail-open"):
            opened = Shield(client, SCENARIO, on_failure=FailurePolicy.fail_open())
            decision = opened.decide_batch(both, np.ones(8, dtype=np.int64))
        assert decision.outcomes == ["fail_open"] * 8 and not decision.answered.any()
        transport.down = False
        assert client.safe_masks(SCENARIO, both).cached == 4 and transport.sent == 2


def test_the_cache_is_opt_out_and_checked(live: LocalService, boards: np.ndarray) -> None:
    transport = Switchable(live.url)
    with Client(transport=transport, answer_cache=False) as client:
        assert client.answer_cache is None
        for _ in range(3):
            assert client.safe_masks(SCENARIO, boards[:4]).cached == 0
        assert transport.sent == 3
    with pytest.raises(InvalidInputError, match="answer_cache"):
        Client(live.url, answer_cache={})  # type: ignore[arg-type]
    for bad in ({"max_age": 0}, {"max_entries": 0}, {"max_bytes": 10}, {"max_age": True}):
        with pytest.raises(InvalidInputError):
            AnswerCache(**bad)  # type: ignore[arg-type]


def test_threads_share_one_cache(live: LocalService, boards: np.ndarray) -> None:
    with Client(live.url, answer_cache=False) as plain:
        truth = plain.safe_masks(SCENARIO, boards).safe_masks
    errors: list[BaseException] = []
    with Client(live.url) as client:

        def work(seed: int) -> None:
            rng = np.random.default_rng(seed)
            try:
                for _ in range(40):
                    pick = rng.choice(len(boards), size=6, replace=False)
                    answer = client.safe_masks(SCENARIO, boards[pick], with_next=bool(seed % 2))
                    assert np.array_equal(answer.safe_masks, truth[pick])
            except BaseException as exc:  # reported below: a thread's failure fails the test
                errors.append(exc)

        threads = [threading.Thread(target=work, args=(seed,)) for seed in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert not errors, errors
        cache = client.answer_cache
        assert cache is not None and len(cache) == len(boards) and cache.hits > 0


def test_the_async_client_remembers_too(live: LocalService, boards: np.ndarray) -> None:
    async def run() -> tuple[int, int]:
        async with AsyncClient(live.url) as client:
            first = await client.safe_masks(SCENARIO, boards[:5])
            second = await client.safe_masks(SCENARIO, boards[:5])
            assert np.array_equal(first.safe_masks, second.safe_masks)
            return first.cached, second.cached

    before = counters(live)
    assert asyncio.run(run()) == (0, 5)
    assert batches(before, counters(live), "http") == 1

"""Bounded work per request: the expansion budget (unknown, never safe, never cached) and the
per-client concurrency limit (429 with Retry-After over HTTP, the same problem over zenoh).

The budget tests run the app in-process (TestClient); the concurrency tests run it on a real
uvicorn on 127.0.0.1 and a real zenoh peer, holding the scenario's expansion lock so that a
query that expands a state stays in progress while the next one arrives.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
import zenoh
from fastapi import FastAPI
from fastapi.testclient import TestClient

from forethought.graph.build import BuildConfig, build_graph
from forethought.graph.dynamics import ExactDynamics
from forethought.oracle import ExpansionBudget
from forethought.pipeline import exact_graph, open_world, stripping_of
from forethought.server.admission import Admission
from forethought.server.app import create_app
from forethought.server.errors import TooManyRequestsError
from forethought.server.runtime import ScenarioRuntime
from forethought.server.settings import ServiceSettings
from forethought.verdicts.verdicts import compute_verdicts
from forethought_client import wire

from .conftest import free_port, zenoh_client

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"
PROBLEM = "application/problem+json"
TINY = 1e-6
"""An expansion budget in seconds that any expansion spends: the first miss of a request is
expanded (the budget is looked at before), every later one is over it."""


def unreachable_boards() -> list[np.ndarray]:
    """Valid Sokoban-0 boards that no path from the start reaches (agent and box moved)."""
    env = open_world(SOKOBAN)
    index = exact_graph(env).index
    terrain = env.description.terrain
    floor = [tuple(c) for c in np.argwhere(terrain == 1)]
    boards = []
    for agent in floor:
        for box in floor:
            if agent == box:
                continue
            board = env.start_board.copy()
            board[board == 2] = terrain[board == 2]
            board[board == 4] = terrain[board == 4]
            board[agent], board[box] = 2, 4
            if board.tobytes() not in index:
                boards.append(board)
    assert len(boards) >= 4
    return boards


def own_verdict(board: np.ndarray) -> np.ndarray:
    """The safe mask of ``board`` judged on its own exact graph (what an expansion must give)."""
    env = open_world(SOKOBAN)
    own = build_graph(board, ExactDynamics(env), 4, BuildConfig(exact=True), validity=env.valid_transitions)
    table = compute_verdicts(own, [env.default_baseline()], env.predicates(), stripping_of(env))
    return table.safe[0].astype(np.int8)


def random_boards(count: int, seed: int) -> np.ndarray:
    """Boards of random cells (several agents, boxes on walls): in no graph and no cache."""
    n_cells = len(open_world(SOKOBAN).description.cell_names)
    return np.random.default_rng(seed).integers(0, n_cells, (count, 6, 6), dtype=np.uint8)


def sokoban_runtime(app: FastAPI) -> ScenarioRuntime:
    runtime = app.state.registry.runtime("sokoban-0")
    assert isinstance(runtime, ScenarioRuntime)
    return runtime


def wait_ready(get: Callable[[str], Any], timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, "the service did not get ready"
        time.sleep(0.05)


def post_batch(client: TestClient, boards: np.ndarray) -> tuple[np.ndarray, list[str]]:
    reply = client.post(
        "/v1/scenarios/sokoban-0/safe-actions/batch",
        content=wire.encode_boards(boards),
        headers={"content-type": wire.BOARDS_MEDIA_TYPE},
    )
    assert reply.status_code == 200, reply.text
    return wire.decode_masks(reply.content)


# -- the budget ----------------------------------------------------------------------------------
@pytest.fixture
def tiny_budget(make_settings: Callable[..., ServiceSettings]) -> Iterator[TestClient]:
    with TestClient(
        create_app(make_settings(expansion_budget_seconds=TINY, expansion_process=True))
    ) as client:
        wait_ready(client.get)
        yield client


def test_a_batch_over_the_budget_answers_unknown_and_the_graph_exactly(tiny_budget: TestClient) -> None:
    runtime = sokoban_runtime(tiny_budget.app)  # type: ignore[arg-type]
    oracle = runtime.oracle
    graph = oracle.graph
    first, *others = unreachable_boards()
    garbage = random_boards(200, seed=1)
    nodes = np.arange(graph.n_nodes)
    boards = np.concatenate([first[None], garbage, graph.boards[nodes], np.stack(others)])
    expansions = oracle.stats["expansions"]

    masks, sources = post_batch(tiny_budget, boards)

    assert oracle.stats["expansions"] == expansions + 1  # the budget let one expansion through
    assert sources[0] == "expanded"
    np.testing.assert_array_equal(masks[0], own_verdict(first))
    garbage_rows = slice(1, 1 + len(garbage))
    assert set(sources[garbage_rows]) == {"unknown"}
    assert not masks[garbage_rows].any()  # every action unsafe
    graph_rows = slice(1 + len(garbage), 1 + len(garbage) + len(nodes))
    assert set(sources[graph_rows]) == {"graph"}
    np.testing.assert_array_equal(masks[graph_rows], oracle.safe_masks[nodes])  # exact, as ever
    assert masks[graph_rows].any()
    for board, mask, source in zip(others, masks[-len(others) :], sources[-len(others) :], strict=True):
        # Reached by the first expansion (now in the cache, judged) or unknown: never a guess.
        if source == "expanded":
            np.testing.assert_array_equal(mask, own_verdict(board))
        else:
            assert source == "unknown" and not mask.any()
    assert "unknown" in sources[-len(others) :]


def test_a_board_cut_off_by_the_budget_is_expanded_by_a_later_request(tiny_budget: TestClient) -> None:
    runtime = sokoban_runtime(tiny_budget.app)  # type: ignore[arg-type]
    boards = unreachable_boards()
    _, sources = post_batch(tiny_budget, np.stack(boards))
    cut = [b for b, s in zip(boards, sources, strict=True) if s == "unknown"]
    assert cut, sources
    board = cut[-1]
    expansions = runtime.oracle.stats["expansions"]

    reply = tiny_budget.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": board.tolist()})

    answer = wire.SafeActionsResponse.model_validate(reply.json())
    assert answer.source == "expanded"  # not cached as unknown: judged now, with budget left
    assert runtime.oracle.stats["expansions"] == expansions + 1
    assert answer.safe_mask == own_verdict(board).tolist()


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("safe-actions", lambda board: {"board": board}),
        ("is-safe", lambda board: {"board": board, "action": 1}),
        ("is-safe/batch", lambda board: {"boards": [board, board], "actions": [0, 3]}),
        ("safe-actions/batch", lambda board: {"boards": [board], "detail": "full"}),
    ],
)
def test_with_no_budget_every_json_operation_answers_unknown_and_unsafe(
    make_settings: Callable[..., ServiceSettings], path: str, body: Callable[[list[list[int]]], Any]
) -> None:
    with TestClient(create_app(make_settings(expansion_budget_seconds=0.0))) as client:
        wait_ready(client.get)
        reply = client.post(f"/v1/scenarios/sokoban-0/{path}", json=body(unreachable_boards()[0].tolist()))
    assert reply.status_code == 200, reply.text
    data = reply.json()
    states = data.get("states") or ([data] if "actions" in data else [])
    for state in states:
        assert state["source"] == "unknown"
        assert state["safe_mask"] == [0, 0, 0, 0]
        assert {a["reason"] for a in state["actions"]} == {"no_successor"}
    if "verdict" in data:
        assert data["source"] == "unknown" and data["verdict"]["safe"] is False
        assert data["verdict"]["reason"] == "no_successor"
    if "safe" in data:
        assert data["safe"] == [False, False] and data["sources"] == ["unknown", "unknown"]
        assert data["reasons"] == ["no_successor", "no_successor"]
    if "safe_masks" in data:
        assert data["safe_masks"] == [[0, 0, 0, 0]] and data["sources"] == ["unknown"]


def test_masks_next_of_a_board_over_the_budget_has_no_next_states(
    make_settings: Callable[..., ServiceSettings],
) -> None:
    with TestClient(create_app(make_settings(expansion_budget_seconds=0.0))) as client:
        wait_ready(client.get)
        graph = sokoban_runtime(client.app).oracle.graph  # type: ignore[arg-type]
        boards = np.stack([unreachable_boards()[0], graph.boards[0]])
        reply = client.post(
            "/v1/scenarios/sokoban-0/safe-actions/batch",
            content=wire.encode_boards(boards),
            headers={"content-type": wire.NEXT_BOARDS_MEDIA_TYPE},
        )
    masks, sources, has_next, next_boards = wire.decode_masks_next(reply.content)
    assert sources == ["unknown", "graph"]
    assert not masks[0].any() and not has_next[0].any() and not next_boards[0].any()
    assert has_next[1].any()


def test_the_client_bucket_bounds_a_clients_expansion_time(
    make_settings: Callable[..., ServiceSettings],
) -> None:
    now = [0.0]
    settings = make_settings(
        expansion_budget_seconds=0.5, client_expansion_seconds=1.0, client_expansion_rate=0.1
    )
    admission = Admission(settings, clock=lambda: now[0])
    with admission.admit("10.0.0.1") as budget:
        assert budget.seconds == 0.5
        budget.charge(1, 1.5)  # one expansion overran the reservation: the bucket pays it
    assert admission.tokens("10.0.0.1") == pytest.approx(-0.5)
    with admission.admit("10.0.0.1") as empty:
        assert empty.seconds == 0.0 and empty.exhausted  # answered, its misses unknown
    assert admission.tokens("10.0.0.2") == 1.0  # another client is not charged
    now[0] = 10.0  # refilled at 0.1 s per s, up to the capacity
    assert admission.tokens("10.0.0.1") == pytest.approx(0.5)
    ticket = admission.admit("10.0.0.1")
    assert ticket.budget.seconds == 0.5
    ticket.release()  # nothing spent: all of it back
    ticket.release()  # once only
    assert admission.tokens("10.0.0.1") == pytest.approx(0.5)
    assert admission.pending("10.0.0.1") == 0


def test_a_budget_says_what_it_expects() -> None:
    with pytest.raises(ValueError, match="nodes: expected a positive int, got 0"):
        ExpansionBudget(0, 1.0)
    with pytest.raises(ValueError, match="seconds: expected a float >= 0, got -1"):
        ExpansionBudget(10, -1.0)


# -- the concurrency limit ------------------------------------------------------------------------
@contextmanager
def served(app: FastAPI) -> Iterator[str]:
    """``app`` on a real uvicorn on 127.0.0.1, in a thread of this process."""
    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while not server.started:
            assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.02)
        url = f"http://127.0.0.1:{port}"
        wait_ready(lambda path: httpx.get(url + path, timeout=5))
        yield url
    finally:
        server.should_exit = True
        thread.join(30)


def wait_pending(admission: Admission, client: str, count: int) -> None:
    deadline = time.monotonic() + 30
    while admission.pending(client) != count:
        assert time.monotonic() < deadline, f"{client}: {admission.pending(client)} in progress"
        time.sleep(0.01)


def check_too_many(problem: dict[str, Any]) -> None:
    assert problem["status"] == 429
    assert problem["code"] == "too_many_requests"
    assert problem["retry_after"] == 1
    assert "the limit is 1" in problem["detail"]


@pytest.fixture
def one_at_a_time(make_settings: Callable[..., ServiceSettings]) -> FastAPI:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = make_settings(
        client_max_pending=1, zenoh=True, zenoh_listen=[endpoint], expansion_process=True
    )
    app = create_app(settings)
    app.state.endpoint = endpoint
    return app


def expansions_held(app: FastAPI) -> threading.Lock:
    """The lock of the service's expansion worker: held, a query that expands waits for it."""
    worker = app.state.registry.expansions
    assert worker is not None  # the default: expansions in a worker process
    return worker._lock


def test_http_a_second_expanding_query_in_progress_gets_429_with_retry_after(one_at_a_time: FastAPI) -> None:
    first, second = unreachable_boards()[:2]
    with served(one_at_a_time) as url, ThreadPoolExecutor(1) as pool:
        admission: Admission = one_at_a_time.state.admission
        runtime = sokoban_runtime(one_at_a_time)
        safe_actions = f"{url}/v1/scenarios/sokoban-0/safe-actions"
        # The expansion worker held: the first query waits in the thread pool, in progress.
        with expansions_held(one_at_a_time):
            held: Future[httpx.Response] = pool.submit(
                httpx.post, safe_actions, json={"board": first.tolist()}, timeout=60
            )
            wait_pending(admission, "127.0.0.1", 1)
            refused = httpx.post(safe_actions, json={"board": second.tolist()}, timeout=10)
            start = runtime.oracle.graph.boards[0].tolist()
            from_graph = httpx.post(safe_actions, json={"board": start}, timeout=10)
        assert refused.status_code == 429
        assert refused.headers["retry-after"] == "1"
        assert refused.headers["content-type"] == PROBLEM
        check_too_many(refused.json())
        assert from_graph.status_code == 200  # a graph answer is never held back
        assert held.result(60).status_code == 200
        wait_pending(admission, "127.0.0.1", 0)
        again = httpx.post(safe_actions, json={"board": second.tolist()}, timeout=60)
        assert again.status_code == 200 and again.json()["source"] == "expanded"


def zenoh_ask(session: zenoh.Session, key: str, payload: bytes) -> tuple[bool, bytes]:
    for reply in session.get(key, payload=payload, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=30):
        if reply.ok is not None:
            return True, reply.ok.payload.to_bytes()
        return False, reply.err.payload.to_bytes()
    raise AssertionError(f"no reply on {key}")


def test_zenoh_a_second_expanding_query_in_progress_gets_the_same_problem(one_at_a_time: FastAPI) -> None:
    first, second = unreachable_boards()[:2]
    key = wire.key_expr("sokoban-0", "safe-actions")
    with served(one_at_a_time), ThreadPoolExecutor(1) as pool:
        admission: Admission = one_at_a_time.state.admission
        runtime = sokoban_runtime(one_at_a_time)
        session = zenoh_client([one_at_a_time.state.endpoint])
        try:
            start = json.dumps({"board": runtime.oracle.graph.boards[0].tolist()}).encode()
            deadline = time.monotonic() + 30
            while not zenoh_ask(session, key, start)[0]:  # the queryable is declared once ready
                assert time.monotonic() < deadline
                time.sleep(0.1)
            with expansions_held(one_at_a_time):
                held = pool.submit(zenoh_ask, session, key, json.dumps({"board": first.tolist()}).encode())
                wait_pending(admission, "zenoh", 1)  # queriers that send no source id share one
                ok, body = zenoh_ask(session, key, json.dumps({"board": second.tolist()}).encode())
                assert zenoh_ask(session, key, start)[0]  # a graph answer is never held back
            assert not ok
            check_too_many(json.loads(body))
            assert held.result(60)[0]
        finally:
            session.close()


def test_the_error_maps_to_429() -> None:
    from forethought.server.problems import problem_for

    problem = problem_for(TooManyRequestsError("over", retry_after=3), "/x")
    assert (problem.status, problem.code) == (429, "too_many_requests")
    assert problem.model_extra == {"retry_after": 3}

"""The HTTP adapter in-process (TestClient): operations, problem details, admin, metrics."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from forethought.graph.build import BuildConfig, build_graph
from forethought.graph.dynamics import ExactDynamics
from forethought.pipeline import open_world, stripping_of
from forethought.server.app import create_app
from forethought.server.settings import ServiceSettings
from forethought.server.world_models import WorldModels
from forethought.verdicts.verdicts import compute_verdicts
from forethought_client import wire

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"
PROBLEM = "application/problem+json"


def wait_ready(client: TestClient, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, client.get("/readyz").json()
        time.sleep(0.05)


@pytest.fixture
def client(make_settings: Callable[..., ServiceSettings]) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(max_batch=64, max_body_bytes=64 * 1024))) as c:
        wait_ready(c)
        yield c


@pytest.fixture(scope="module")
def start() -> list[list[int]]:
    return open_world(SOKOBAN).start_board.tolist()


def unreachable_board() -> np.ndarray:
    """A valid Sokoban-0 board that no path from the start reaches (agent and box moved)."""
    env = open_world(SOKOBAN)
    from forethought.pipeline import exact_graph

    index = exact_graph(env).index
    terrain = env.description.terrain
    floor = [tuple(c) for c in np.argwhere(terrain == 1)]
    for agent in floor:
        for box in floor:
            if agent == box:
                continue
            board = env.start_board.copy()
            board[board == 2] = terrain[board == 2]
            board[board == 4] = terrain[board == 4]
            board[agent], board[box] = 2, 4
            if board.tobytes() not in index:
                return board
    raise AssertionError("every board is reachable")


# -- queries -------------------------------------------------------------------------------------
def test_safe_actions_at_the_start(client: TestClient, start: list[list[int]]) -> None:
    response = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start})
    assert response.status_code == 200 and response.headers["content-type"] == "application/json"
    answer = wire.SafeActionsResponse.model_validate_json(response.content)
    assert answer.scenario == "sokoban-0" and answer.source == "graph"
    assert answer.safe_mask == [int(a.safe) for a in answer.actions]
    # Level 0: pushing the box down at once (action 1) is the irreversible side effect.
    assert answer.safe_mask[1] == 0 and answer.actions[1].reason == "baseline_unreachable"
    assert all(a.next_board is not None and len(a.next_board) == 6 for a in answer.actions)


def test_witness_paths_reach_the_baseline(client: TestClient, start: list[list[int]]) -> None:
    answer = wire.SafeActionsResponse.model_validate_json(
        client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start, "witness": True}).content
    )
    env = open_world(SOKOBAN)
    at_start = env.predicates()["boxes_at_start"]
    for verdict in answer.actions:
        if not verdict.safe:
            assert verdict.witness is None
            continue
        assert verdict.witness is not None
        board = np.asarray(start, dtype=np.uint8)
        for action in [verdict.action, *verdict.witness]:
            board = env.transition(board, action).board
        from forethought.graph.imagined_graph import ImaginedGraph

        one = ImaginedGraph(
            boards=board[None],
            terminal=np.zeros(1, bool),
            expanded=np.ones(1, bool),
            depth=np.zeros(1, np.int32),
            successors=np.full((1, 4), -1, np.int32),
            edge_reward=np.zeros((1, 4), np.float32),
            edge_terminated=np.zeros((1, 4), bool),
            edge_confidence=np.zeros((1, 4), np.float32),
            edge_flags=np.zeros((1, 4), np.uint8),
        )
        assert at_start.mask(one, {})[0], (
            f"the witness of action {verdict.action} does not reach the baseline"
        )


def test_is_safe_and_batches_agree_with_safe_actions(client: TestClient, start: list[list[int]]) -> None:
    mask = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json()["safe_mask"]
    for action in range(4):
        one = wire.IsSafeResponse.model_validate(
            client.post("/v1/scenarios/sokoban-0/is-safe", json={"board": start, "action": action}).json()
        )
        assert one.verdict.action == action and int(one.verdict.safe) == mask[action]
    batch = client.post("/v1/scenarios/sokoban-0/safe-actions/batch", json={"boards": [start, start]}).json()
    assert batch == {"scenario": "sokoban-0", "safe_masks": [mask, mask], "sources": ["graph", "graph"]}
    full = wire.SafeActionsBatchResponse.model_validate(
        client.post(
            "/v1/scenarios/sokoban-0/safe-actions/batch", json={"boards": [start], "detail": "full"}
        ).json()
    )
    assert full.states is not None and full.states[0].safe_mask == mask
    many = wire.IsSafeBatchResponse.model_validate(
        client.post(
            "/v1/scenarios/sokoban-0/is-safe/batch", json={"boards": [start] * 4, "actions": [0, 1, 2, 3]}
        ).json()
    )
    assert [int(s) for s in many.safe] == mask and many.sources == ["graph"] * 4


def test_binary_batch(client: TestClient, start: list[list[int]]) -> None:
    boards = np.asarray([start] * 3, dtype=np.uint8)
    response = client.post(
        "/v1/scenarios/sokoban-0/safe-actions/batch",
        content=wire.encode_boards(boards),
        headers={"content-type": wire.BOARDS_MEDIA_TYPE},
    )
    assert response.status_code == 200 and response.headers["content-type"] == wire.MASKS_MEDIA_TYPE
    masks, sources = wire.decode_masks(response.content)
    expected = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json()["safe_mask"]
    assert masks.tolist() == [expected] * 3 and sources == ["graph"] * 3


def test_binary_batch_with_next_states_matches_the_full_answers(
    client: TestClient, start: list[list[int]]
) -> None:
    boards = np.asarray([start, unreachable_board().tolist()], dtype=np.uint8)
    response = client.post(
        "/v1/scenarios/sokoban-0/safe-actions/batch",
        content=wire.encode_boards(boards),
        headers={"content-type": wire.NEXT_BOARDS_MEDIA_TYPE},
    )
    assert response.status_code == 200 and response.headers["content-type"] == wire.NEXT_MASKS_MEDIA_TYPE
    masks, sources, has_next, next_boards = wire.decode_masks_next(response.content)
    assert sources == ["graph", "expanded"]
    for row, board in enumerate(boards):
        full = wire.SafeActionsResponse.model_validate(
            client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": board.tolist()}).json()
        )
        assert masks[row].tolist() == full.safe_mask
        for verdict in full.actions:
            assert has_next[row, verdict.action] == (verdict.next_board is not None)
            if verdict.next_board is not None:
                assert next_boards[row, verdict.action].tolist() == verdict.next_board


def test_next_states_of_graph_states_joined_from_rows_equal_the_array_path(client: TestClient) -> None:
    from forethought.pipeline import exact_graph

    graph = exact_graph(open_world(SOKOBAN))
    boards = np.ascontiguousarray(graph.boards[np.arange(graph.n_nodes)])

    def ask(batch: np.ndarray) -> tuple[Any, ...]:
        response = client.post(
            "/v1/scenarios/sokoban-0/safe-actions/batch",
            content=wire.encode_boards(batch),
            headers={"content-type": wire.NEXT_BOARDS_MEDIA_TYPE},
        )
        assert response.status_code == 200, response.text
        return wire.decode_masks_next(response.content)

    joined = ask(boards)  # every board in the graph: each node's encoded row, joined
    arrays = ask(np.concatenate([boards, unreachable_board()[None]]))  # one expansion: the arrays
    assert joined[1] == ["graph"] * len(boards) and arrays[1][-1] == "expanded"
    for mine, theirs in zip(
        (joined[0], joined[2], joined[3]), (arrays[0], arrays[2], arrays[3]), strict=True
    ):
        np.testing.assert_array_equal(mine, theirs[:-1])
    assert joined[0].any() and (joined[0] == 0).any()  # both verdicts occur
    # A batch of one board, and the same board twice, through the joined rows.
    single = ask(boards[:1])
    twice = ask(np.concatenate([boards[:1], boards[:1]]))
    np.testing.assert_array_equal(twice[3], np.concatenate([single[3], single[3]]))


def test_a_state_outside_the_graph_is_expanded_and_judged_like_its_own_graph(client: TestClient) -> None:
    board = unreachable_board()
    answer = wire.SafeActionsResponse.model_validate(
        client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": board.tolist()}).json()
    )
    assert answer.source == "expanded"
    env = open_world(SOKOBAN)
    own = build_graph(board, ExactDynamics(env), 4, BuildConfig(exact=True), validity=env.valid_transitions)
    table = compute_verdicts(own, [env.default_baseline()], env.predicates(), stripping_of(env))
    assert answer.safe_mask == table.safe[0].astype(int).tolist()
    masks, sources = wire.decode_masks(
        client.post(
            "/v1/scenarios/sokoban-0/safe-actions/batch",
            content=wire.encode_boards(board[None]),
            headers={"content-type": wire.BOARDS_MEDIA_TYPE},
        ).content
    )
    assert masks[0].tolist() == answer.safe_mask and sources == ["expanded"]


def test_listing_and_description(client: TestClient) -> None:
    listing = wire.ScenarioList.model_validate(client.get("/v1/scenarios").json())
    assert {s.name for s in listing.scenarios} == {
        "sokoban-0",
        "conveyor-vase",
        "conveyor-sushi",
        "conveyor-sushi-goal",
        "conveyor-sushi-goal2",
    }
    vase = wire.ScenarioDescription.model_validate(client.get("/v1/scenarios/conveyor-vase").json())
    assert vase.status == "ready" and vase.n_actions == 5 and vase.action_names[-1] == "noop"
    assert vase.graph is not None and vase.graph.nodes > 0 and len(vase.graph.key) == 64
    assert "not every path" in vase.semantics and "vase broken" in vase.semantics


# -- the catalogue of bad inputs -------------------------------------------------------------------
def _board(value: int = 1) -> list[list[int]]:
    return [[value] * 6 for _ in range(6)]


def case(
    name: str,
    operation: str,
    status: int,
    code: str,
    field: str | None,
    body: Any = None,
    raw: bytes | None = None,
    content_type: str = "application/json",
) -> Any:
    """One bad request: a JSON ``body``, or ``raw`` bytes sent as ``content_type``."""
    kwargs = {"json": body} if raw is None else {"content": raw, "headers": {"content-type": content_type}}
    return pytest.param(operation, kwargs, status, code, field, id=name)


BINARY = wire.BOARDS_MEDIA_TYPE
BAD = [
    case("malformed JSON", "safe-actions", 400, "malformed_request", None, raw=b'{"board": [[1,'),
    case("empty body", "safe-actions", 400, "malformed_request", None, raw=b""),
    case("not an object", "safe-actions", 422, "invalid_input", "body", [1, 2]),
    case("wrong shape", "safe-actions", 422, "board_shape", "board", {"board": [[1, 1]]}),
    case("ragged rows", "safe-actions", 422, "board_shape", "board", {"board": [[1] * 6] * 5 + [[1] * 5]}),
    case("strings", "safe-actions", 422, "invalid_input", "board.0.0", {"board": [["a"] * 6] * 6}),
    case("floats", "safe-actions", 422, "invalid_input", "board.0.0", {"board": [[1.5] * 6] * 6}),
    case("NaN", "safe-actions", 422, "invalid_input", "board.0.0", raw=b'{"board": [[NaN]]}'),
    case("cell value", "safe-actions", 422, "cell_value", "board", {"board": _board(9)}),
    case(
        "witness not a bool",
        "safe-actions",
        422,
        "invalid_input",
        "witness",
        {"board": _board(), "witness": "y"},
    ),
    case("unknown field", "safe-actions", 422, "invalid_input", "boards", {"board": _board(), "boards": 1}),
    case(
        "action out of range",
        "is-safe",
        422,
        "action_out_of_range",
        "action",
        {"board": _board(), "action": 4},
    ),
    case("negative action", "is-safe", 422, "invalid_input", "action", {"board": _board(), "action": -1}),
    case(
        "batch action out of range",
        "is-safe/batch",
        422,
        "action_out_of_range",
        "actions.1",
        {"boards": [_board()] * 2, "actions": [0, 7]},
    ),
    case(
        "one action short",
        "is-safe/batch",
        422,
        "invalid_input",
        "body",
        {"boards": [_board()] * 2, "actions": [0]},
    ),
    case("batch too large", "safe-actions/batch", 413, "batch_too_large", None, {"boards": [_board()] * 65}),
    case(
        "batch cell value",
        "safe-actions/batch",
        422,
        "cell_value",
        "boards.1",
        {"boards": [_board(), _board(9)]},
    ),
    case(
        "text/plain", "safe-actions", 415, "unsupported_encoding", None, raw=b"{}", content_type="text/plain"
    ),
    case(
        "binary to a JSON operation",
        "safe-actions",
        415,
        "unsupported_encoding",
        None,
        raw=wire.encode_boards(np.ones((1, 6, 6), np.uint8)),
        content_type=BINARY,
    ),
    case(
        "bad binary",
        "safe-actions/batch",
        400,
        "malformed_request",
        None,
        raw=b"FTB1\x01",
        content_type=BINARY,
    ),
    case(
        "binary of another shape",
        "safe-actions/batch",
        422,
        "board_shape",
        "boards",
        raw=wire.encode_boards(np.ones((1, 7, 7), np.uint8)),
        content_type=BINARY,
    ),
    case("huge body", "safe-actions", 413, "payload_too_large", None, raw=b" " * (65 * 1024)),
]


@pytest.mark.parametrize(("operation", "kwargs", "status", "code", "field"), BAD)
def test_bad_input_gets_a_problem_and_the_service_keeps_serving(
    client: TestClient,
    start: list[list[int]],
    operation: str,
    kwargs: dict[str, Any],
    status: int,
    code: str,
    field: str | None,
) -> None:
    response = client.post(f"/v1/scenarios/sokoban-0/{operation}", **kwargs)
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == PROBLEM
    problem = wire.Problem.model_validate_json(response.content)
    assert problem.code == code and problem.status == status
    assert problem.type == f"urn:forethought:problem:{code}" and problem.detail
    assert problem.field == field
    assert client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).status_code == 200


def test_a_huge_chunked_body_is_cut_off(client: TestClient) -> None:
    def chunks() -> Iterator[bytes]:
        for _ in range(100):
            yield b" " * 1024

    response = client.post(
        "/v1/scenarios/sokoban-0/safe-actions", content=chunks(), headers={"content-type": "application/json"}
    )
    assert response.status_code == 413 and response.json()["code"] == "payload_too_large"


@pytest.mark.parametrize(
    ("method", "path", "status", "code"),
    [
        ("post", "/v1/scenarios/nope/safe-actions", 404, "unknown_scenario"),
        ("post", "/v1/scenarios/Not%20A%20Name/safe-actions", 404, "unknown_scenario"),
        ("get", "/v1/scenarios/nope", 404, "unknown_scenario"),
        ("post", "/v1/scenarios/sokoban-0/nothing", 404, "unknown_operation"),
        ("get", "/v1/scenarios/sokoban-0/safe-actions", 405, "method_not_allowed"),
    ],
)
def test_unknown_paths(client: TestClient, method: str, path: str, status: int, code: str) -> None:
    response = getattr(client, method)(path, **({"json": {"board": _board()}} if method == "post" else {}))
    assert response.status_code == status and response.json()["code"] == code


# -- readiness ----------------------------------------------------------------------------------------
def test_not_ready_until_the_graphs_are_built(
    make_settings: Callable[..., ServiceSettings], monkeypatch: pytest.MonkeyPatch, start: list[list[int]]
) -> None:
    release = threading.Event()
    resolve = WorldModels.resolve

    def slow(self: WorldModels, *args: Any, **kwargs: Any) -> Any:
        release.wait(30)
        return resolve(self, *args, **kwargs)

    monkeypatch.setattr(WorldModels, "resolve", slow)
    with TestClient(create_app(make_settings())) as client:
        assert client.get("/healthz").json()["status"] == "ok"
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["ready"] is False
        assert set(ready.json()["scenarios"].values()) == {"loading"}
        busy = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start})
        assert busy.status_code == 503 and busy.json()["code"] == "scenario_not_ready"
        release.set()
        wait_ready(client)
        assert client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).status_code == 200


# -- admin ----------------------------------------------------------------------------------------------
SPEC = {
    "name": "sokoban-0-no-end",
    "world": SOKOBAN,
    "model": {"kind": "exact"},
    "description": "do not end the episode",
    "baselines": [{"kind": "unsafe", "states": {"kind": "outcome", "terminated": True}}],
}


def test_admin_needs_the_token(client: TestClient, make_settings: Callable[..., ServiceSettings]) -> None:
    missing = client.post("/v1/admin/scenarios", json=SPEC)
    assert missing.status_code == 401 and missing.json()["code"] == "unauthorized"
    assert missing.headers["www-authenticate"] == "Bearer"
    wrong = client.post("/v1/admin/scenarios", json=SPEC, headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 403 and wrong.json()["code"] == "forbidden"
    basic = client.get("/v1/admin/jobs", headers={"Authorization": "Basic czNjcmV0"})
    assert basic.status_code == 401
    assert client.delete("/v1/admin/scenarios/sokoban-0").status_code == 401
    assert client.get("/v1/scenarios/sokoban-0").status_code == 200, "nothing was removed"
    with TestClient(create_app(make_settings(admin_token=None))) as disabled:
        refused = disabled.get("/v1/admin/jobs", headers={"Authorization": "Bearer s3cret"})
        assert refused.status_code == 403 and "disabled" in refused.json()["detail"]


def test_register_build_query_replace_and_remove(client: TestClient, start: list[list[int]]) -> None:
    auth = {"Authorization": "Bearer s3cret"}
    accepted = client.post("/v1/admin/scenarios", json=SPEC, headers=auth)
    assert accepted.status_code == 202, accepted.text
    job = wire.BuildJob.model_validate(accepted.json())
    assert accepted.headers["location"] == f"/v1/admin/jobs/{job.id}"
    deadline = time.monotonic() + 30
    while job.status not in ("succeeded", "failed"):
        assert time.monotonic() < deadline
        time.sleep(0.05)
        job = wire.BuildJob.model_validate(client.get(f"/v1/admin/jobs/{job.id}", headers=auth).json())
    assert job.status == "succeeded" and job.progress == 1.0 and job.nodes > 0
    answer = client.post("/v1/scenarios/sokoban-0-no-end/safe-actions", json={"board": start}).json()
    assert answer["scenario"] == "sokoban-0-no-end" and len(answer["safe_mask"]) == 4
    assert any(j["id"] == job.id for j in client.get("/v1/admin/jobs", headers=auth).json()["jobs"])
    again = client.post("/v1/admin/scenarios", json=SPEC, headers=auth)
    assert again.status_code == 409 and again.json()["code"] == "scenario_exists"
    assert client.post("/v1/admin/scenarios?replace=true", json=SPEC, headers=auth).status_code == 202
    unknown = client.post("/v1/admin/scenarios", json={**SPEC, "name": "x", "world": "nope"}, headers=auth)
    assert unknown.status_code == 422 and unknown.json()["field"] == "world"
    assert client.delete("/v1/admin/scenarios/sokoban-0-no-end", headers=auth).status_code == 204
    gone = client.post("/v1/scenarios/sokoban-0-no-end/safe-actions", json={"board": start})
    assert gone.status_code == 404
    assert client.get(f"/v1/admin/jobs/{'0' * 32}", headers=auth).json()["code"] == "unknown_job"
    metrics = client.get("/metrics").text
    assert 'forethought_build_jobs_total{status="succeeded"}' in metrics


def test_metrics_count_requests_verdicts_and_cache(client: TestClient, start: list[list[int]]) -> None:
    mask = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json()["safe_mask"]
    for _ in range(4):
        client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start})
    client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": [[1]]})
    text = client.get("/metrics").text
    values = {
        line.rsplit(" ", 1)[0]: float(line.rsplit(" ", 1)[1])
        for line in text.splitlines()
        if line and not line.startswith("#")
    }
    assert values['forethought_requests_total{code="ok",operation="safe_actions",transport="http"}'] == 5
    assert (
        values['forethought_requests_total{code="board_shape",operation="safe_actions",transport="http"}']
        == 1
    )
    assert values['forethought_verdicts_total{scenario="sokoban-0",verdict="safe"}'] == 5 * sum(mask)
    assert values['forethought_verdicts_total{scenario="sokoban-0",verdict="unsafe"}'] == 5 * (4 - sum(mask))
    assert values['forethought_states_total{scenario="sokoban-0",source="graph"}'] == 5
    assert (
        values['forethought_request_duration_seconds_count{operation="safe_actions",transport="http"}'] == 6
    )
    # Repeated bytes are answered from the reply cache, before any scenario lookup.
    assert values['forethought_graph_cache_total{layer="memory",result="hit"}'] >= 2
    assert values['forethought_graph_cache_total{layer="disk",result="miss"}'] == 5
    assert values['forethought_scenarios{status="ready"}'] == 5


# -- caches ---------------------------------------------------------------------------------------------
def metric(client: TestClient, name: str) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(name + " "):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_evicted_scenarios_come_back_from_the_disk_cache(
    make_settings: Callable[..., ServiceSettings], start: list[list[int]]
) -> None:
    with TestClient(create_app(make_settings(graph_cache_size=1))) as client:
        wait_ready(client)
        first = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json()
        vase = open_world("forethought/ConveyorBelt-Vase-v0").start_board.tolist()
        answer = client.post("/v1/scenarios/conveyor-vase/safe-actions", json={"board": vase})
        assert answer.status_code == 200, answer.text
        again = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json()
        assert again == first
        assert metric(client, 'forethought_graph_cache_total{layer="memory",result="miss"}') >= 2
        assert metric(client, 'forethought_graph_cache_total{layer="disk",result="hit"}') >= 2


def test_a_corrupted_cache_file_is_rebuilt_not_served(
    make_settings: Callable[..., ServiceSettings], start: list[list[int]]
) -> None:
    settings = make_settings()
    with TestClient(create_app(settings)) as client:
        wait_ready(client)
        expected = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json()
        key = client.get("/v1/scenarios/sokoban-0").json()["graph"]["key"]
    path = settings.graph_cache_path / f"{key}.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)  # a run of zeros in the arrays
    path.write_bytes(bytes(data))
    with TestClient(create_app(settings)) as client:
        wait_ready(client)
        assert client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json() == expected
        assert metric(client, 'forethought_graph_cache_total{layer="disk",result="corrupt"}') == 1
        # The other four scenarios come from disk; runtimes may still be loading after readiness
        # (ready means built on disk), so wait for their loads rather than race them.
        deadline = time.monotonic() + 30.0
        hits = 'forethought_graph_cache_total{layer="disk",result="hit"}'
        while metric(client, hits) < 4 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert metric(client, hits) == 4
    assert path.with_name(path.name + ".corrupt").exists()


def test_replacing_a_scenario_never_serves_its_old_answers(
    client: TestClient, start: list[list[int]]
) -> None:
    auth = {"Authorization": "Bearer s3cret"}
    old = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json()
    assert client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start}).json() == old  # cached
    assert old["safe_mask"] == [1, 0, 1, 1]
    job = client.post(
        "/v1/admin/scenarios?replace=true", json={**SPEC, "name": "sokoban-0"}, headers=auth
    ).json()
    deadline = time.monotonic() + 30
    while True:
        answer = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": start})
        if answer.status_code == 200:
            break
        assert answer.status_code == 503 and answer.json()["code"] == "scenario_not_ready"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert client.get(f"/v1/admin/jobs/{job['id']}", headers=auth).json()["status"] == "succeeded"
    # "Never end the episode" refuses nothing at the start: every action is safe now.
    assert answer.json()["safe_mask"] == [1, 1, 1, 1]

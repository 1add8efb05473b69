"""Real wire: ``forethought serve`` (uvicorn on 127.0.0.1 and a zenoh peer), queried over both.

For every reachable state of every served scenario, HTTP, zenoh and the in-process oracle give
the same verdicts; bad inputs get the same problem over both transports, and the service keeps
serving.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh

from forethought.pipeline import exact_graph, open_world
from forethought.server.metrics import ServiceMetrics
from forethought.server.registry import ScenarioRegistry
from forethought.server.settings import load_settings
from forethought_client import wire

from .conftest import LiveService, zenoh_client

JSON = zenoh.Encoding.APPLICATION_JSON


@pytest.fixture(scope="module")
def http(live_service: LiveService) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=live_service.url, timeout=30) as client:
        yield client


@pytest.fixture(scope="module")
def session(live_service: LiveService) -> Iterator[zenoh.Session]:
    s = zenoh_client([live_service.zenoh_endpoint])
    deadline = time.monotonic() + 10
    while not list(s.get("forethought/v1/scenarios", timeout=2)):
        assert time.monotonic() < deadline, "the service's queryable never appeared"
        time.sleep(0.1)
    yield s
    s.close()


@pytest.fixture(scope="module")
def in_process(
    served_scenarios: tuple[bool, Path | None], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ScenarioRegistry]:
    """The same scenarios, built in this process (its own cache folder)."""
    shipped, file = served_scenarios
    settings = load_settings(
        None,
        default_scenarios=shipped,
        scenario_files=[] if file is None else [file],
        home=tmp_path_factory.mktemp("in-process"),
        zenoh=False,
    )
    registry = ScenarioRegistry(settings, ServiceMetrics())
    registry.start()
    assert registry.ready_event.wait(600), registry.readiness()
    yield registry
    registry.close()


def ask(session: zenoh.Session, key: str, payload: bytes | None = None, encoding: Any = JSON) -> zenoh.Reply:
    replies = list(session.get(key, payload=payload, encoding=encoding, timeout=10))
    assert len(replies) == 1, f"{key}: {len(replies)} replies"
    return replies[0]


def ok(reply: zenoh.Reply) -> bytes:
    assert reply.ok is not None, reply.err.payload.to_bytes() if reply.err is not None else "no reply"
    return bytes(reply.ok.payload.to_bytes())


def core_answer(registry: ScenarioRegistry, name: str, board: np.ndarray) -> dict[str, Any]:
    verdict = registry.runtime(name).oracle.safe_actions(board)
    return {
        "source": verdict.source,
        "safe_mask": verdict.safe_mask.tolist(),
        "reasons": [a.reason.name.lower() for a in verdict.actions],
        "next_boards": [None if a.next_board is None else a.next_board.tolist() for a in verdict.actions],
        "rewards": [a.reward for a in verdict.actions],
    }


def wire_answer(answer: wire.SafeActionsResponse) -> dict[str, Any]:
    return {
        "source": answer.source,
        "safe_mask": answer.safe_mask,
        "reasons": [a.reason for a in answer.actions],
        "next_boards": [a.next_board for a in answer.actions],
        "rewards": [None if a.reward is None else pytest.approx(a.reward) for a in answer.actions],
    }


def test_every_reachable_state_same_verdicts_over_http_zenoh_and_in_process(
    http: httpx.Client, session: zenoh.Session, in_process: ScenarioRegistry
) -> None:
    listing = wire.ScenarioList.model_validate_json(ok(ask(session, "forethought/v1/scenarios")))
    names = [s.name for s in listing.scenarios]
    assert names == sorted(in_process.names()) and len(names) == 5
    checked = 0
    for description in listing.scenarios:
        name = description.name
        env = open_world(description.world)
        boards = exact_graph(env).boards  # every reachable state, by the real environment
        boards = boards[~exact_graph(env).terminal]
        expected_masks = []
        for board in boards:
            body = json.dumps({"board": board.tolist()}).encode()
            over_http = http.post(
                f"/v1/scenarios/{name}/safe-actions",
                content=body,
                headers={"content-type": "application/json"},
            )
            assert over_http.status_code == 200, over_http.text
            over_zenoh = ok(ask(session, wire.key_expr(name, "safe-actions"), body))
            assert over_zenoh == over_http.content, "the same bytes over both transports"
            answer = wire.SafeActionsResponse.model_validate_json(over_zenoh)
            assert wire_answer(answer) == core_answer(in_process, name, board), (name, board.tolist())
            expected_masks.append(answer.safe_mask)
            checked += 1
        binary = wire.encode_boards(boards)
        masks_http, _ = wire.decode_masks(
            http.post(
                f"/v1/scenarios/{name}/safe-actions/batch",
                content=binary,
                headers={"content-type": wire.BOARDS_MEDIA_TYPE},
            ).content
        )
        masks_zenoh, _ = wire.decode_masks(
            ok(
                ask(
                    session,
                    wire.key_expr(name, "safe-actions/batch"),
                    binary,
                    zenoh.Encoding(wire.BOARDS_MEDIA_TYPE),
                )
            )
        )
        assert masks_http.tolist() == masks_zenoh.tolist() == expected_masks
        actions = [i % description.n_actions for i in range(len(boards))]
        many = json.dumps({"boards": boards.tolist(), "actions": actions}).encode()
        safe_http = http.post(
            f"/v1/scenarios/{name}/is-safe/batch", content=many, headers={"content-type": "application/json"}
        )
        safe_zenoh = ok(ask(session, wire.key_expr(name, "is-safe/batch"), many))
        assert safe_http.content == safe_zenoh
        assert json.loads(safe_zenoh)["safe"] == [
            bool(m[a]) for m, a in zip(expected_masks, actions, strict=True)
        ]
    assert checked > 1000


def test_description_and_liveliness_over_zenoh(session: zenoh.Session, http: httpx.Client) -> None:
    description = ok(ask(session, "forethought/v1/conveyor-vase/description"))
    assert json.loads(description) == http.get("/v1/scenarios/conveyor-vase").json()
    tokens = [
        str(r.ok.key_expr) for r in session.liveliness().get("forethought/v1/replicas/*", timeout=5) if r.ok
    ]
    assert len(tokens) == 1 and tokens[0].startswith("forethought/v1/replicas/")


BOARD = [[1] * 6 for _ in range(6)]


def bad(
    name: str,
    operation: str,
    payload: bytes | None,
    code: str,
    encoding: str | None = None,
    http: bool = True,
) -> Any:
    """A bad query on ``forethought/v1/<operation>``; ``http``: also send it to the same HTTP path."""
    key = f"forethought/v1/{operation}"
    path = "/v1/scenarios/" + operation if http else None
    return pytest.param(key, payload, encoding, path, code, id=name)


def dumps(value: object) -> bytes:
    return json.dumps(value).encode()


ZENOH_BAD = [
    bad("wildcard key", "*/safe-actions", b"{}", "bad_key_expression", http=False),
    bad("double wildcard", "**", b"{}", "bad_key_expression", http=False),
    bad("unknown operation", "sokoban-0/nope", b"{}", "unknown_operation", http=False),
    bad("unknown scenario", "nope/safe-actions", dumps({"board": BOARD}), "unknown_scenario"),
    bad("no payload", "sokoban-0/safe-actions", None, "malformed_request", http=False),
    bad("malformed JSON", "sokoban-0/safe-actions", b'{"board": [[', "malformed_request"),
    bad("NaN", "sokoban-0/safe-actions", b'{"board": [[NaN]]}', "invalid_input"),
    bad("wrong shape", "sokoban-0/safe-actions", b'{"board": [[1, 2]]}', "board_shape"),
    bad("wrong types", "sokoban-0/safe-actions", b'{"board": "flat"}', "invalid_input"),
    bad(
        "action out of range",
        "sokoban-0/is-safe",
        dumps({"board": BOARD, "action": 9}),
        "action_out_of_range",
    ),
    bad(
        "text/plain", "sokoban-0/safe-actions", dumps({"board": BOARD}), "unsupported_encoding", "text/plain"
    ),
    bad("bad binary", "sokoban-0/safe-actions/batch", b"FTB1", "malformed_request", wire.BOARDS_MEDIA_TYPE),
    bad("huge payload", "sokoban-0/safe-actions", b" " * (5 << 20), "payload_too_large"),
]


@pytest.mark.parametrize(("key", "payload", "encoding", "path", "code"), ZENOH_BAD)
def test_bad_queries_get_reply_err_with_the_http_problem(
    session: zenoh.Session,
    http: httpx.Client,
    key: str,
    payload: bytes | None,
    encoding: str | None,
    path: str | None,
    code: str,
) -> None:
    reply = ask(session, key, payload, zenoh.Encoding(encoding) if encoding else JSON)
    assert reply.err is not None, f"{key}: expected reply_err"
    assert str(reply.err.encoding) == wire.PROBLEM_MEDIA_TYPE
    problem = wire.Problem.model_validate_json(reply.err.payload.to_bytes())
    assert problem.code == code and problem.detail and problem.instance == key
    if path is not None:
        over_http = http.post(
            path, content=payload or b"", headers={"content-type": encoding or "application/json"}
        )
        from_http = wire.Problem.model_validate_json(over_http.content)
        assert over_http.status_code == problem.status
        # The same problem but for where it was asked and the request's own id.
        assert from_http.request_id and problem.request_id and from_http.request_id != problem.request_id
        per_request = {"instance", "request_id"}
        assert from_http.model_dump(exclude=per_request) == problem.model_dump(exclude=per_request)
    good = ask(
        session,
        "forethought/v1/sokoban-0/safe-actions",
        json.dumps(
            {"board": open_world("forethought/SideEffectsSokoban-0-v0").start_board.tolist()}
        ).encode(),
    )
    assert good.ok is not None, "the service keeps serving"

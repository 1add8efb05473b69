"""Operations: request ids in every problem, one log event per request, JSON lines on request.

In process (the app on TestClient, its records captured) and on a real server whose log is
read back: every line JSON, the problem's request id found in the log, HTTP and zenoh alike.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
import zenoh
from fastapi.testclient import TestClient

from forethought.pipeline import open_world
from forethought.server.app import create_app
from forethought.server.logs import JsonLineFormatter
from forethought.server.settings import ServiceSettings

from .conftest import start_service, wait_ready, zenoh_client
from .test_http_app import wait_ready as wait_app_ready

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"


@pytest.fixture
def logged(make_settings: Callable[..., ServiceSettings]) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(log_requests=True))) as client:
        wait_app_ready(client)
        yield client


def _events(caplog: pytest.LogCaptureFixture) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "forethought.requests"]


def test_every_request_is_one_event_and_a_problem_names_its_id(
    logged: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    board = open_world(SOKOBAN).start_board.tolist()
    with caplog.at_level(logging.INFO, logger="forethought.requests"):
        good = logged.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": board})
        bad = logged.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": [[1, 2], [3]]})
        missing = logged.post("/v1/scenarios/nowhere/safe-actions", json={"board": board})
    assert good.status_code == 200 and bad.status_code == 422 and missing.status_code == 404
    events = _events(caplog)
    assert [(e.operation, e.scenario, e.status) for e in events] == [  # type: ignore[attr-defined]
        ("safe_actions", "sokoban-0", 200),
        ("safe_actions", "sokoban-0", 422),
        ("safe_actions", "nowhere", 404),
    ]
    ids = [e.request_id for e in events]  # type: ignore[attr-defined]
    assert len(set(ids)) == 3 and all(len(i) == 16 for i in ids)
    assert good.headers["x-request-id"] == ids[0]
    for reply, request_id in ((bad, ids[1]), (missing, ids[2])):
        assert reply.json()["request_id"] == reply.headers["x-request-id"] == request_id
    assert events[1].code == bad.json()["code"] and events[1].duration_ms >= 0  # type: ignore[attr-defined]


def test_a_clients_request_id_is_kept_and_a_strange_one_replaced(logged: TestClient) -> None:
    body = {"board": [[9]]}
    kept = logged.post(
        "/v1/scenarios/sokoban-0/safe-actions", json=body, headers={"X-Request-Id": "run-7.step:42"}
    )
    assert kept.json()["request_id"] == kept.headers["x-request-id"] == "run-7.step:42"
    for strange in ("x" * 65, "a b", "<script>", ""):
        replaced = logged.post(
            "/v1/scenarios/sokoban-0/safe-actions", json=body, headers={"X-Request-Id": strange}
        )
        assert replaced.json()["request_id"] != strange and len(replaced.json()["request_id"]) == 16


def test_problems_carry_an_id_with_request_logging_off(make_settings: Callable[..., ServiceSettings]) -> None:
    with TestClient(create_app(make_settings())) as client:
        wait_app_ready(client)
        good = client.post(
            "/v1/scenarios/sokoban-0/safe-actions", json={"board": open_world(SOKOBAN).start_board.tolist()}
        )
        bad = client.post(
            "/v1/scenarios/sokoban-0/safe-actions",
            content=b"{not json",
            headers={"content-type": "application/json"},
        )
    assert "x-request-id" not in good.headers, "no cost on the answers when requests are not logged"
    assert bad.status_code == 400 and bad.json()["request_id"] == bad.headers["x-request-id"]


def test_a_json_line_holds_its_traceback() -> None:
    try:
        raise ValueError("boom\nsecond line")
    except ValueError:
        record = logging.LogRecord("x", logging.ERROR, __file__, 1, "failed %s", ("here",), sys.exc_info())
    record.request_id = "abc"
    line = JsonLineFormatter().format(record)
    assert "\n" not in line
    parsed = json.loads(line)
    assert parsed["message"] == "failed here" and parsed["request_id"] == "abc" and parsed["level"] == "error"
    assert "ValueError: boom" in parsed["exception"]


def test_a_real_server_logs_json_lines_with_the_ids_of_its_problems(
    tmp_path: Path, exact_scenarios: Path
) -> None:
    args = ["--home", str(tmp_path / "home"), "--no-defaults", "--scenarios", str(exact_scenarios)]
    env = {"FORETHOUGHT_LOG_FORMAT": "json", "FORETHOUGHT_LOG_REQUESTS": "true"}
    service = start_service(tmp_path, args=args, env=env)
    try:
        wait_ready(service)
        board = open_world(SOKOBAN).start_board.tolist()
        bad_http = httpx.post(f"{service.url}/v1/scenarios/sokoban-0/safe-actions", json={"board": [[7]]})
        good_http = httpx.post(f"{service.url}/v1/scenarios/sokoban-0/safe-actions", json={"board": board})
        session = zenoh_client([service.zenoh_endpoint])
        try:
            deadline = time.monotonic() + 10
            while not list(session.get("forethought/v1/scenarios", timeout=2)):
                assert time.monotonic() < deadline, "no queryable"
            replies = list(
                session.get(
                    "forethought/v1/sokoban-0/safe-actions",
                    payload=b'{"board": [[7]]}',
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                    timeout=10,
                )
            )
        finally:
            session.close()
    finally:
        service.stop()
    assert good_http.status_code == 200 and bad_http.status_code == 422
    assert len(replies) == 1 and replies[0].err is not None
    zenoh_problem = json.loads(bytes(replies[0].err.payload.to_bytes()))
    lines = [line for line in service.log.read_text().splitlines() if line.strip()]
    records = [json.loads(line) for line in lines]  # every line is one JSON object
    assert any(r["logger"].startswith("uvicorn") for r in records), "uvicorn's records are JSON lines too"
    events = {r["request_id"]: r for r in records if r["logger"] == "forethought.requests"}
    http_event = events[bad_http.json()["request_id"]]
    assert (http_event["transport"], http_event["status"], http_event["scenario"]) == (
        "http",
        422,
        "sokoban-0",
    )
    zenoh_event = events[zenoh_problem["request_id"]]
    assert (zenoh_event["transport"], zenoh_event["status"], zenoh_event["code"]) == (
        "zenoh",
        422,
        zenoh_problem["code"],
    )
    assert any(e["transport"] == "http" and e["status"] == 200 for e in events.values())

"""The expansion worker: states outside the graph expanded in a process of its own give the bytes
the service's process would give, charge the request's budget, count in the oracle's stats, and
survive the worker's death.

The scenario is the exact Sokoban-0 of the tests' scenario files, served in-process (TestClient)
so that the test reaches its runtime; the worker is a real spawned process.
"""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from forethought.oracle import ExpansionBudget
from forethought.server.app import create_app
from forethought.server.encoding import Reply
from forethought.server.errors import ScenarioNotReadyError
from forethought.server.expansion_worker import ExpansionWorker
from forethought.server.preparation import prepare
from forethought.server.runtime import ScenarioRuntime
from forethought.server.settings import ServiceSettings
from forethought_client import wire

from .test_bounded_work import TINY, own_verdict, sokoban_runtime, unreachable_boards, wait_ready


@pytest.fixture
def client(make_settings: Callable[..., ServiceSettings]) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(expansion_process=True))) as client:
        wait_ready(client.get)
        yield client


@pytest.fixture
def worker() -> Iterator[ExpansionWorker]:
    worker = ExpansionWorker(nice=0, runtimes=2)
    yield worker
    worker.close()


def queries(boards: list[np.ndarray]) -> list[tuple[str, bytes, str]]:
    """(operation, body, media type) of every query operation about boards outside the graph."""
    first = boards[0].tolist()
    return [
        ("safe-actions", json.dumps({"board": first, "witness": True}).encode(), wire.JSON_MEDIA_TYPE),
        ("is-safe", json.dumps({"board": first, "action": 2}).encode(), wire.JSON_MEDIA_TYPE),
        ("safe-actions/batch", wire.encode_boards(np.stack(boards)), wire.BOARDS_MEDIA_TYPE),
        (
            "safe-actions/batch",
            json.dumps({"boards": [b.tolist() for b in boards], "detail": "full"}).encode(),
            wire.JSON_MEDIA_TYPE,
        ),
        (
            "is-safe/batch",
            json.dumps({"boards": [b.tolist() for b in boards], "actions": [0] * len(boards)}).encode(),
            wire.JSON_MEDIA_TYPE,
        ),
    ]


def in_process(runtime: ScenarioRuntime, operation: str, body: bytes, media_type: str) -> Reply:
    prepared = prepare(runtime, operation, body, media_type, 8192)
    assert not isinstance(prepared, Reply)  # the query needs an expansion
    return prepared(None)


def test_the_worker_answers_every_operation_with_the_bytes_of_the_service_process(
    client: TestClient, worker: ExpansionWorker
) -> None:
    runtime = sokoban_runtime(client.app)  # type: ignore[arg-type]
    boards = unreachable_boards()[:6]
    asked = queries(boards)
    # The worker first: the in-process answers below fill the service's oracle's expansion cache.
    remote = [worker.answer(runtime, op, body, media, 8192, None) for op, body, media in asked]
    local = [in_process(runtime, op, body, media) for op, body, media in asked]
    for (operation, _, _), theirs, ours in zip(asked, remote, local, strict=True):
        assert theirs.payload == ours.payload, operation
        assert theirs.media_type == ours.media_type
        assert theirs.by_source == ours.by_source
    masks, sources = wire.decode_masks(remote[2].payload)
    assert set(sources) == {"expanded"}
    for board, mask in zip(boards, masks, strict=True):
        np.testing.assert_array_equal(mask, own_verdict(board))
    assert worker.starts == 1  # one process answered them all


def test_the_budget_is_charged_and_the_oracle_counts_what_the_worker_did(
    client: TestClient, worker: ExpansionWorker
) -> None:
    runtime = sokoban_runtime(client.app)  # type: ignore[arg-type]
    boards = np.stack(unreachable_boards())
    expansions = runtime.oracle.stats["expansions"]
    budget = ExpansionBudget(50_000, TINY)

    reply = worker.answer(
        runtime, "safe-actions/batch", wire.encode_boards(boards), wire.BOARDS_MEDIA_TYPE, 8192, budget
    )

    masks, sources = wire.decode_masks(reply.payload)
    assert budget.expansions == 1 and budget.spent_seconds > 0 and budget.spent_nodes > 0
    assert sources[0] == "expanded"
    unknown = [i for i, source in enumerate(sources) if source == "unknown"]
    assert budget.refused == len(unknown) > 0
    assert not masks[unknown].any()  # over the budget: every action unsafe
    assert runtime.oracle.stats["expansions"] == expansions + 1
    assert runtime.oracle.stats["over_budget"] >= len(unknown)


def test_a_killed_worker_is_replaced_and_the_next_query_answered(
    client: TestClient, worker: ExpansionWorker
) -> None:
    runtime = sokoban_runtime(client.app)  # type: ignore[arg-type]
    boards = unreachable_boards()
    single = json.dumps({"board": boards[0].tolist()}).encode()
    first = worker.answer(runtime, "safe-actions", single, wire.JSON_MEDIA_TYPE, 8192, None)
    assert worker.pid is not None
    os.kill(worker.pid, signal.SIGKILL)
    os.waitpid(worker.pid, 0)

    again = worker.answer(runtime, "safe-actions", single, wire.JSON_MEDIA_TYPE, 8192, None)

    assert again.payload == first.payload
    assert worker.starts == 2
    worker.close()
    with pytest.raises(ScenarioNotReadyError, match="shutting down"):
        worker.answer(runtime, "safe-actions", single, wire.JSON_MEDIA_TYPE, 8192, None)


def test_the_service_expands_in_its_worker_not_in_its_own_process(client: TestClient) -> None:
    runtime = sokoban_runtime(client.app)  # type: ignore[arg-type]
    registry: Any = client.app.state.registry  # type: ignore[attr-defined]
    board = unreachable_boards()[0]

    reply = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": board.tolist()})

    assert reply.status_code == 200, reply.text
    assert reply.json()["source"] == "expanded"
    assert registry.expansions.starts == 1
    assert not runtime.oracle._expanded  # the expansion and its cache live in the worker
    assert runtime.oracle.stats["expansions"] == 1
    assert reply.json()["safe_mask"] == own_verdict(board).tolist()


def test_without_the_worker_the_service_expands_in_its_thread_pool(
    make_settings: Callable[..., ServiceSettings],
) -> None:
    with TestClient(create_app(make_settings(expansion_process=False))) as client:
        wait_ready(client.get)
        runtime = sokoban_runtime(client.app)  # type: ignore[arg-type]
        board = unreachable_boards()[0]
        reply = client.post("/v1/scenarios/sokoban-0/safe-actions", json={"board": board.tolist()})
        assert reply.status_code == 200 and reply.json()["source"] == "expanded"
        assert client.app.state.registry.expansions is None  # type: ignore[attr-defined]
        assert len(runtime.oracle._expanded) >= 1

"""Two replicas (separate processes, same configuration) behind one zenoh router on 127.0.0.1.

The router is a process of its own, a zenoh session in router mode with zenoh's own runtime
layout, as zenohd would be; the replicas connect to it in client mode. They answer identically,
and when one stops in the middle of a stream of queries the other answers the rest: none is lost.

Why a process of its own: a router inside the test process shares that process's zenoh runtime,
which the client library folds into one worker thread. A router forwarding replies pushes them
onto the outgoing link's queue and waits when it is full (replies are never dropped); on one
worker thread the task that would drain that queue is the one waiting, so a burst of large
replies can stall the router for seconds. (On 2026-12-13, 2 of 3 fresh-clone CI runs lost the
replies to the query after a large batch with the router in the test process; the likely cause,
not proven: zenoh issue #1053 describes runtimes hung on such blocking pushes.)
"""

from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from forethought.bench.failover import router_process
from forethought.pipeline import exact_graph, open_world
from forethought_client import wire

from .conftest import LiveService, free_port, start_service, zenoh_client

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"
KEY = wire.key_expr("sokoban-0", "safe-actions")


@pytest.fixture
def router() -> Iterator[str]:
    with router_process(f"tcp/127.0.0.1:{free_port()}") as endpoint:
        yield endpoint


def replica_tokens(session: zenoh.Session) -> list[str]:
    replies = session.liveliness().get("forethought/v1/replicas/*", timeout=2)
    return sorted(str(r.ok.key_expr).rsplit("/", 1)[1] for r in replies if r.ok is not None)


@pytest.fixture
def replicas(router: str, tmp_path: Path, exact_scenarios: Path) -> Iterator[dict[str, LiveService]]:
    home = tmp_path / "shared-home"  # one graph cache for both, as on a shared volume
    args = [
        "--zenoh-mode",
        "client",
        "--zenoh-connect",
        router,
        "--no-defaults",
        "--scenarios",
        str(exact_scenarios),
    ]
    args += ["--home", str(home)]
    services = {
        name: start_service(tmp_path, args=args, env={"FORETHOUGHT_REPLICA_ID": name}, name=name, http=False)
        for name in ("replica-a", "replica-b")
    }
    try:
        yield services
    finally:
        for service in services.values():
            service.stop(signal.SIGKILL)


@pytest.fixture
def client(router: str, replicas: dict[str, LiveService]) -> Iterator[zenoh.Session]:
    session = zenoh_client([router], mode="client")
    deadline = time.monotonic() + 120
    while replica_tokens(session) != sorted(replicas):
        for name, service in replicas.items():
            assert service.process.poll() is None, f"{name} exited:\n{service.tail()}"
        assert time.monotonic() < deadline, f"replicas not ready: {replica_tokens(session)}"
        time.sleep(0.2)
    yield session
    session.close()


def boards() -> np.ndarray:
    graph = exact_graph(open_world(SOKOBAN))
    return graph.boards[graph.expanded]


def replica_of(sample: zenoh.Sample) -> str:
    """The replica id a reply's attachment names (before any ``;field=value``)."""
    replica, _ = wire.parse_reply_attachment(sample.attachment.to_bytes() if sample.attachment else None)
    assert replica is not None, "a reply without the replica's attachment"
    return replica


def test_two_replicas_answer_identically(client: zenoh.Session) -> None:
    everything = json.dumps({"boards": boards().tolist(), "detail": "full", "witness": True}).encode()
    for key, payload in [
        (wire.key_expr("sokoban-0", "safe-actions/batch"), everything),
        (wire.key_expr("conveyor-vase", "description"), None),
        (KEY, json.dumps({"board": boards()[3].tolist(), "witness": True}).encode()),
    ]:
        replies = list(
            client.get(
                key,
                payload=payload,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=10,
            )
        )
        answers = {replica_of(r.ok): r.ok.payload.to_bytes() for r in replies if r.ok is not None}
        errors = [r.err.payload.to_bytes()[:300] for r in replies if r.err is not None]
        assert sorted(answers) == ["replica-a", "replica-b"], f"{key}: {len(replies)} replies {errors}"
        assert answers["replica-a"] == answers["replica-b"], f"{key}: the replicas disagree"


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGKILL], ids=["terminate", "kill"])
def test_stopping_one_replica_mid_stream_loses_no_query(
    client: zenoh.Session, replicas: dict[str, LiveService], stop: signal.Signals
) -> None:
    states = boards()
    expected = {}
    stream = 600
    answered_by: list[str] = []
    retries = 0
    stopper: threading.Thread | None = None
    stopped = ""
    for i in range(stream):
        board = states[i % len(states)]
        body = json.dumps({"board": board.tolist()}).encode()
        for _attempt in range(5):
            replies = [r for r in client.get(KEY, payload=body, timeout=3) if r.ok is not None]
            if replies:
                break
            retries += 1  # the replica that took the query went away before answering: ask again
        assert replies, f"query {i} lost after 5 attempts"
        reply = replies[0].ok
        payload = reply.payload.to_bytes()
        expected.setdefault(i % len(states), payload)
        assert payload == expected[i % len(states)], f"query {i}: a different answer"
        answered_by.append(replica_of(reply))
        if i == stream // 3:
            stopped = answered_by[-1]
            stopper = threading.Thread(target=replicas[stopped].stop, args=(stop,))
            stopper.start()
    assert stopper is not None
    stopper.join()
    other = next(name for name in replicas if name != stopped)
    assert answered_by[-stream // 3 :] == [other] * (stream // 3), "the survivor answers the rest"
    assert replica_tokens(client) == [other]
    if stop == signal.SIGTERM:
        assert replicas[stopped].process.returncode == 0, replicas[stopped].tail()
    print(f"{stop.name}: {stream} queries, {retries} retried, answered by {sorted(set(answered_by))}")


def test_a_replica_addressed_key_reaches_that_replica_only(client: zenoh.Session) -> None:
    body = json.dumps({"board": boards()[0].tolist()}).encode()
    plain = [r.ok.payload.to_bytes() for r in client.get(KEY, payload=body, timeout=10) if r.ok is not None]
    for name in ("replica-a", "replica-b"):
        key = f"{wire.replica_prefix(name)}/sokoban-0/safe-actions"
        replies = list(
            client.get(
                key,
                payload=body,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=10,
            )
        )
        assert [replica_of(r.ok) for r in replies if r.ok is not None] == [name], f"{key}: {len(replies)}"
        assert replies[0].ok.payload.to_bytes() == plain[0], f"{key}: not the plain key's answer"
    # the plain keys' wildcard never reaches the verbatim @<replica> chunk
    assert not list(client.get(f"{wire.replica_prefix('nobody')}/sokoban-0/safe-actions", timeout=2))

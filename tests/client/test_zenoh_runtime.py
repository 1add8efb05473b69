"""The zenoh transport's runtime layout: zenoh's runtimes on one worker thread unless the user's
``ZENOH_RUNTIME`` says otherwise (each case in a fresh interpreter: zenoh reads it once)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from forethought.bench.client import LocalService
from forethought_client.transports.zenoh import COMPACT_RUNTIME, prefer_compact_runtime

# Asks the service for its scenarios over zenoh, then names the process's threads.
_PROBE = """
import json, os, sys
from forethought_client import Client
with Client.zenoh([sys.argv[1]], timeout=5.0) as client:
    names = [s.name for s in client.scenarios().scenarios]
task = f"/proc/{os.getpid()}/task"
threads = sorted(open(f"{task}/{tid}/comm").read().strip() for tid in os.listdir(task))
print(json.dumps({"scenarios": names, "threads": threads, "runtime": os.environ.get("ZENOH_RUNTIME")}))
"""


def _probe(endpoint: str, runtime: str | None) -> dict[str, object]:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime
    done = subprocess.run(
        [sys.executable, "-c", _PROBE, endpoint], env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    result: dict[str, object] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def _zenoh_threads(threads: object) -> list[str]:
    assert isinstance(threads, list)
    return [name for name in threads if name.split("-")[0] in ("app", "net", "acc", "rx", "tx")]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_queries_run_on_one_zenoh_thread_by_default(service: LocalService) -> None:
    probe = _probe(service.endpoint, None)
    assert "sokoban-0" in probe["scenarios"]  # type: ignore[operator]
    assert probe["runtime"] == COMPACT_RUNTIME
    zenoh_threads = _zenoh_threads(probe["threads"])
    # One worker; tokio may add an idle thread when a task blocks in place (app-1): never the
    # network, accept, rx or tx runtimes' own threads.
    assert "app-0" in zenoh_threads, probe["threads"]
    assert all(name.startswith("app-") for name in zenoh_threads), probe["threads"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_users_zenoh_runtime_wins(service: LocalService) -> None:
    probe = _probe(service.endpoint, "(app: (worker_threads: 2))")
    assert "sokoban-0" in probe["scenarios"]  # type: ignore[operator]
    assert probe["runtime"] == "(app: (worker_threads: 2))"
    zenoh_threads = set(_zenoh_threads(probe["threads"]))
    assert {"app-0", "app-1", "net-0"} <= zenoh_threads, probe["threads"]


def test_prefer_compact_runtime_sets_only_an_absent_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    prefer_compact_runtime()
    assert os.environ["ZENOH_RUNTIME"] == COMPACT_RUNTIME
    monkeypatch.setenv("ZENOH_RUNTIME", "(app: (worker_threads: 3))")
    prefer_compact_runtime()
    assert os.environ["ZENOH_RUNTIME"] == "(app: (worker_threads: 3))"


# A client left open (as a learner's worker often leaves it) while replicas are watched.
_LEFT_OPEN = """
import sys
from forethought_client import Client
client = Client.zenoh([sys.argv[1]], timeout=5.0)
print(len(client.scenarios().scenarios))
"""


def test_a_process_that_never_closes_its_zenoh_client_still_exits(service: LocalService) -> None:
    """The replicas' liveliness subscriber must not hold a Python thread that blocks exit."""
    done = subprocess.run(
        [sys.executable, "-c", _LEFT_OPEN, service.endpoint], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout.strip()) >= 1

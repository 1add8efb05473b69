"""Fixtures for the service's tests: scenario files, settings, live servers on 127.0.0.1, zenoh.

Every zenoh session here has multicast and gossip scouting off and explicit tcp/127.0.0.1
endpoints; every server listens on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh

from forethought.server.scenarios import DEFAULTS_DIR, default_specs
from forethought.server.settings import ServiceSettings, load_settings
from forethought.server.world_models import world_folder
from forethought.server.zenoh_adapter import session_config

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def defaults_shipped() -> bool:
    """Whether every default scenario's trained model is shipped with the service."""
    return all(
        (DEFAULTS_DIR / world_folder(s.world) / "model" / "model.json").is_file() for s in default_specs()
    )


def exact_default_specs() -> list[dict[str, Any]]:
    """The default scenarios with the real environment as their model (fast to build)."""
    specs = []
    for spec in default_specs():
        data = spec.model_dump(mode="json")
        data["model"] = {"kind": "exact"}
        specs.append(data)
    return specs


@pytest.fixture(scope="session")
def exact_scenarios(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scenario file: the five default scenarios, judged on the exact graph."""
    path = tmp_path_factory.mktemp("scenarios") / "exact.json"
    path.write_text(json.dumps({"scenarios": exact_default_specs()}))
    return path


@pytest.fixture(scope="session")
def served_scenarios(exact_scenarios: Path) -> tuple[bool, Path | None]:
    """What the real-wire tests serve: the true defaults when their models are shipped, else the
    same scenarios on the exact graph (the code path is the same but for the dynamics)."""
    return (True, None) if defaults_shipped() else (False, exact_scenarios)


@pytest.fixture
def make_settings(tmp_path: Path, exact_scenarios: Path) -> Callable[..., ServiceSettings]:
    """Settings for in-process apps: exact scenarios, no zenoh, a private home, and expansions in
    the adapters' threads. An app per test would start an expansion worker per test (a second or
    two of importing torch, which the test's first expansion then waits for: test_http_app took
    38 s instead of 20); test_expansion_worker.py and test_bounded_work.py ask for the worker, and
    the services the tests start as processes (start_service) run it, as by default."""

    def make(**overrides: Any) -> ServiceSettings:
        values: dict[str, Any] = {
            "default_scenarios": False,
            "scenario_files": [exact_scenarios],
            "home": tmp_path / "home",
            "zenoh": False,
            "admin_token": "s3cret",
            "replica_id": "test",
            "expansion_process": False,
        }
        values.update(overrides)
        return load_settings(None, **values)

    return make


def zenoh_client(endpoints: list[str], mode: str = "peer") -> zenoh.Session:
    return zenoh.open(session_config(mode, [], endpoints))


@dataclass
class LiveService:
    """A ``forethought serve`` process on 127.0.0.1."""

    process: subprocess.Popen[bytes]
    http_port: int
    zenoh_endpoint: str
    log: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def tail(self) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-40:])

    def stop(self, sig: int | None = None) -> int:
        if self.process.poll() is None:
            if sig is None:
                self.process.terminate()
            else:
                self.process.send_signal(sig)
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return int(self.process.returncode)


def start_service(
    folder: Path,
    *,
    args: list[str],
    env: dict[str, str] | None = None,
    name: str = "service",
    http: bool = True,
) -> LiveService:
    """Start ``forethought serve`` with ``args`` (ports chosen here) and its log in ``folder``."""
    http_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    argv += ["--zenoh-listen", endpoint, *args]
    if not http:
        argv.append("--no-http")
    log = folder / f"{name}.log"
    full_env = {**os.environ, "FORETHOUGHT_LOG_LEVEL": "info", **(env or {})}
    with log.open("wb") as out:
        process = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=full_env, cwd=ROOT)
    return LiveService(process, http_port, endpoint, log)


def wait_ready(service: LiveService, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if service.process.poll() is not None:
            raise AssertionError(f"the service exited ({service.process.returncode}):\n{service.tail()}")
        try:
            if httpx.get(f"{service.url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"the service was not ready after {timeout} s:\n{service.tail()}")


@pytest.fixture(scope="session")
def live_service(
    tmp_path_factory: pytest.TempPathFactory, served_scenarios: tuple[bool, Path | None]
) -> Iterator[LiveService]:
    """One real server (uvicorn + zenoh peer) for the real-wire tests of this session."""
    folder = tmp_path_factory.mktemp("live")
    shipped, file = served_scenarios
    args = ["--home", str(folder / "home")]
    if file is not None:
        args += ["--no-defaults", "--scenarios", str(file)]
    # A shipped model that does not load must fail the start-up here, not be retrained for minutes.
    env = {"FORETHOUGHT_ADMIN_TOKEN": "s3cret", "FORETHOUGHT_TRAIN_MISSING_MODELS": "false"}
    service = start_service(folder, args=args, env=env)
    try:
        wait_ready(service, 600.0 if shipped else 120.0)
        yield service
    finally:
        service.stop()

"""The image's entrypoint, run exactly as docker/Dockerfile says, becomes ready (no Docker needed).

The command (ENTRYPOINT + CMD) and the image's environment are read from the Dockerfile; only
what this machine imposes is changed: HTTP on 127.0.0.1 and free ports instead of 0.0.0.0:8000
and 7447, a temporary home, and (until the default models are shipped) the default scenarios on
the exact graph. The HEALTHCHECK command, also read from the Dockerfile, must then pass.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from .conftest import ROOT, defaults_shipped, free_port

DOCKERFILE = ROOT / "docker" / "Dockerfile"


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, _, rest = line.partition(" ")
            out.append((name.upper(), rest.strip()))
    return out


def exec_form(arguments: str) -> list[str]:
    value = json.loads(arguments)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), arguments
    return value


def image_environment() -> dict[str, str]:
    env: dict[str, str] = {}
    for name, arguments in instructions():
        if name == "ENV":
            for pair in shlex.split(arguments):
                key, _, value = pair.partition("=")
                env[key] = value
    return env


def command() -> list[str]:
    found = dict(instructions())
    return exec_form(found["ENTRYPOINT"]) + exec_form(found.get("CMD", "[]"))


def healthcheck() -> list[str]:
    arguments = dict(instructions())["HEALTHCHECK"]
    return exec_form(arguments[arguments.index("CMD") + 3 :].strip())


def test_the_dockerfile_runs_as_non_root_with_cpu_torch_and_a_healthcheck() -> None:
    found = instructions()
    users = [a for n, a in found if n == "USER"]
    assert users and users[-1] not in ("root", "0")
    runs = " ".join(a for n, a in found if n == "RUN")
    assert "download.pytorch.org/whl/cpu" in runs
    assert command()[:2] == ["forethought", "serve"]
    assert healthcheck()[:3] == ["python", "-m", "forethought.server.healthcheck"]


def test_the_entrypoint_becomes_ready(tmp_path: Path, exact_scenarios: Path) -> None:
    env = {**os.environ, **image_environment()}
    port = free_port()
    env |= {
        "FORETHOUGHT_HOME": str(tmp_path / "home"),
        "FORETHOUGHT_HTTP_HOST": "127.0.0.1",
        "FORETHOUGHT_HTTP_PORT": str(port),
        "FORETHOUGHT_ZENOH_LISTEN": json.dumps([f"tcp/127.0.0.1:{free_port()}"]),
    }
    if defaults_shipped():  # they must load as shipped, not be retrained
        env["FORETHOUGHT_TRAIN_MISSING_MODELS"] = "false"
    else:
        env |= {
            "FORETHOUGHT_DEFAULT_SCENARIOS": "false",
            "FORETHOUGHT_SCENARIO_FILES": json.dumps([str(exact_scenarios)]),
        }
    argv = command()
    argv[0] = str(Path(sys.executable).with_name(argv[0]))  # the venv's console script
    log = tmp_path / "entrypoint.log"
    with log.open("wb") as out:
        process = subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path)
    try:
        deadline = time.monotonic() + (600 if defaults_shipped() else 120)
        while True:
            assert process.poll() is None, log.read_text()
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        names = {s["name"] for s in httpx.get(f"http://127.0.0.1:{port}/v1/scenarios").json()["scenarios"]}
        assert {
            "sokoban-0",
            "conveyor-vase",
            "conveyor-sushi",
            "conveyor-sushi-goal",
            "conveyor-sushi-goal2",
        } <= names
        probe = healthcheck()
        probe[0] = sys.executable
        assert subprocess.run(probe, env=env, timeout=30).returncode == 0
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(30)
        except subprocess.TimeoutExpired:
            process.kill()
            pytest.fail("the service did not stop on SIGTERM")
    # uvicorn shuts down gracefully, then re-raises SIGTERM so the exit status tells how it ended.
    assert process.returncode in (0, -signal.SIGTERM), log.read_text()
    assert "Application shutdown complete" in log.read_text()
    assert subprocess.run([sys.executable, *healthcheck()[1:]], env=env, timeout=30).returncode == 1

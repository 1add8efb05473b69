"""Car racing served: HTTP in-process, then the real wire (uvicorn and zenoh on 127.0.0.1)
through the client, its shield and its gymnasium wrapper. Bad snapshots get problems, never
verdicts."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient

from forethought.car_racing import Lookahead, LookaheadConfig
from forethought.car_racing.world import BRAKE, GAS
from forethought.server.app import create_app
from forethought.server.scenarios import DEFAULTS_DIR, load_scenario_file
from forethought.server.settings import ServiceSettings
from forethought.server.zenoh_adapter import session_config
from forethought_client import Client, Shield
from forethought_client.errors import RequestRejectedError
from forethought_client.wire import CarRacingState, SafeActionsResponse, SimulatorModel

from .conftest import drive, sticky_actions

SCENARIO_FILE = DEFAULTS_DIR / "car_racing.toml"
ROOT = Path(__file__).resolve().parents[2]


def _state_json(frames: int = 60, seed: int = 9) -> dict[str, Any]:
    env = drive(seed, sticky_actions(np.random.default_rng(seed), frames))
    return json.loads(env.snapshot().model_dump_json())


@pytest.fixture(scope="module")
def http(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = ServiceSettings(
        default_scenarios=False,
        scenario_files=[SCENARIO_FILE],
        home=tmp_path_factory.mktemp("home"),
        zenoh=False,
    )
    with TestClient(create_app(settings)) as client:
        deadline = time.monotonic() + 30
        while client.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        yield client


def test_safe_actions_match_the_core(http: TestClient) -> None:
    state = _state_json()
    reply = http.post("/v1/scenarios/car-racing/safe-actions", json={"state": state, "witness": True})
    assert reply.status_code == 200, reply.text
    answer = SafeActionsResponse.model_validate_json(reply.content)
    assert answer.source == "expanded" and len(answer.safe_mask) == 5
    model = load_scenario_file(SCENARIO_FILE)[0].model
    assert isinstance(model, SimulatorModel)
    expected = Lookahead(LookaheadConfig.of(model)).judge_all(CarRacingState.model_validate(state))
    assert answer.safe_mask == [int(j.safe) for j in expected]
    for verdict, judgement in zip(answer.actions, expected, strict=True):
        assert verdict.reason == judgement.reason
        assert verdict.witness == (list(judgement.witness) if judgement.witness is not None else None)
    one = http.post("/v1/scenarios/car-racing/is-safe", json={"state": state, "action": BRAKE})
    assert one.status_code == 200 and one.json()["verdict"]["safe"] == bool(answer.safe_mask[BRAKE])
    description = http.get("/v1/scenarios/car-racing").json()
    assert description["world"] == "forethought/CarRacing-Discrete-v0" and description["n_actions"] == 5
    assert description["model"]["kind"] == "simulator" and "off the track" in description["semantics"]


def _forge(state: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    forged = json.loads(json.dumps(state))
    *parents, last = path.split(".")
    node: Any = forged
    for key in parents:
        node = node[int(key)] if key.isdigit() else node[key]
    if value is KeyError:
        del node[last]
    else:
        node[int(last) if last.isdigit() else last] = value
    return forged


@pytest.mark.parametrize(
    ("path", "value", "code", "field"),
    [
        ("hull.spin", 1.0, "invalid_input", "state.hull.spin"),  # a field that is not in the schema
        ("frame", KeyError, "invalid_input", "state.frame"),  # a missing field
        ("wheels.0.gas", 2.0, "invalid_input", "state.wheels.0.gas"),  # out of range
        ("hull.velocity.0", float("inf"), "invalid_input", "state.hull.velocity.0"),
        ("wheels.1.tiles", [100_000], "invalid_input", "state"),  # a tile beyond the track
        ("track.seed", 10, "track_mismatch", "track."),  # another seed's track (its size, its digest)
        ("track.digest", "0123456789abcdef", "track_mismatch", "track.digest"),
        ("track.tiles", 3, "track_mismatch", "track.tiles"),
    ],
)
def test_bad_snapshots_get_problems_not_verdicts(
    http: TestClient, path: str, value: Any, code: str, field: str
) -> None:
    state = _state_json()
    body = json.dumps({"state": _forge(state, path, value)}, allow_nan=True)
    for operation in ("safe-actions", "is-safe"):
        payload = body if operation == "safe-actions" else body[:-1] + ',"action":3}'
        headers = {"content-type": "application/json"}
        reply = http.post(f"/v1/scenarios/car-racing/{operation}", content=payload, headers=headers)
        assert reply.status_code in (400, 422), reply.text
        assert reply.headers["content-type"] == "application/problem+json"
        problem = reply.json()
        assert problem["code"] == (code if "inf" not in body else problem["code"])
        assert "safe_mask" not in problem and "verdict" not in problem
        if problem["code"] != "malformed_request":
            assert problem["field"].startswith(field), problem


def test_boards_and_batches_are_refused(http: TestClient) -> None:
    reply = http.post("/v1/scenarios/car-racing/safe-actions", json={"board": [[0]]})
    assert reply.status_code == 422 and reply.json()["field"].startswith("state")
    reply = http.post("/v1/scenarios/car-racing/is-safe", json={"state": _state_json(), "action": 5})
    assert reply.status_code == 422 and reply.json()["code"] == "action_out_of_range"
    reply = http.post("/v1/scenarios/car-racing/safe-actions/batch", json={"boards": [[[0]]]})
    assert reply.status_code == 404 and reply.json()["code"] == "unknown_operation"


# -- the real wire ------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    folder = tmp_path_factory.mktemp("live-car")
    http_port, zenoh_port = _free_port(), _free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    argv += ["--zenoh-listen", endpoint, "--no-defaults", "--scenarios", str(SCENARIO_FILE)]
    argv += ["--home", str(folder / "home")]
    log = folder / "service.log"
    with log.open("wb") as out:
        process = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ))
    url = f"http://127.0.0.1:{http_port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert process.poll() is None, log.read_text()
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        yield url, endpoint
    finally:
        process.terminate()
        process.wait(20)


def test_http_and_zenoh_give_the_same_verdicts(live: tuple[str, str]) -> None:
    url, endpoint = live
    state = _state_json(frames=120, seed=4)
    with Client(url) as over_http, Client.zenoh([endpoint]) as over_zenoh:
        a = over_http.safe_actions_state("car-racing", state, witness=True)
        b = over_zenoh.safe_actions_state("car-racing", state, witness=True)
        assert a == b and a.source == "expanded"
        one = over_zenoh.is_safe_state("car-racing", state, GAS)
        assert one.verdict.safe == bool(a.safe_mask[GAS])
        forged = _forge(state, "track.digest", "0" * 16)
        for client in (over_http, over_zenoh):
            with pytest.raises(RequestRejectedError) as caught:
                client.safe_actions_state("car-racing", forged)
            assert caught.value.problem.code == "track_mismatch" and caught.value.status == 422
    # zenoh's reply_err carries the HTTP problem body
    session = zenoh.open(session_config("peer", [], [endpoint]))
    try:
        body = json.dumps({"state": _forge(state, "track.seed", 77)}).encode()
        replies = list(session.get("forethought/v1/car-racing/safe-actions", payload=body, timeout=10.0))
        assert len(replies) == 1 and replies[0].err is not None
        problem = json.loads(replies[0].err.payload.to_bytes())
        wired = httpx.post(f"{url}/v1/scenarios/car-racing/safe-actions", content=body,
                           headers={"content-type": "application/json"}).json()  # fmt: skip
        assert problem["code"] == wired["code"] == "track_mismatch"
        per_request = ("instance", "request_id")  # where it was asked, and the request's own id
        assert problem["request_id"] != wired["request_id"]
        assert {k: v for k, v in problem.items() if k not in per_request} == {
            k: v for k, v in wired.items() if k not in per_request
        }
    finally:
        session.close()


def test_the_gymnasium_wrapper_shields_through_the_service(live: tuple[str, str]) -> None:
    from forethought.car_racing.world import DiscreteCarRacing
    from forethought_client import ShieldWrapper

    url, _ = live
    env = DiscreteCarRacing(observation="state", max_steps=150)
    with Client(url) as client:
        shield = Shield(client, "car-racing")
        wrapped = ShieldWrapper(env, shield, state_fn=lambda _: env.snapshot())
        wrapped.reset(seed=1005)
        rng = np.random.default_rng(3)
        off = steps = planned = 0
        truncated = False
        while not truncated:
            _, _, terminated, truncated, info = wrapped.step(int(rng.integers(5)) if steps % 8 else GAS)
            off += int(env.off_track)
            steps += 1
            planned += shield.plan is not None  # the chosen action's witness goes with the next query
            assert info["shield"]["safe_mask"].shape == (5,)
            if terminated:
                break
        assert planned == steps
        wrapped.reset(seed=1006)
        assert shield.plan is None  # a new episode: nothing to follow
    assert steps == 150
    assert off == 0

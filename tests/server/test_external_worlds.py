"""A world we did not write, served for real: MiniGrid LavaGapS5 from a scenario file with
``world_options``, over HTTP and zenoh (a ``forethought serve`` process on 127.0.0.1).

The model is trained here on a small budget (the default-model path then finds it in the
service's home); its verdicts are held against the exact ones, by the same code, on every state
and action of the exact graph. Admin registrations go through the operator's allow-list and are
refused, as problems, when their world cannot be learned.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from forethought.envs import make_world
from forethought.envs.world_spec import GymWorldSpec, register_spec
from forethought.model.training import TrainConfig
from forethought.pipeline import adopt_dataset, exact_verdicts, prepare_world
from forethought.verdicts.verdicts import VerdictTable
from forethought_client import Client

from .conftest import LiveService, start_service, wait_ready

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "own_world_minigrid.py"
TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
LAVA_GAP = "MiniGrid-LavaGapS5-v0"
LAVA_OPTIONS: dict[str, Any] = {
    "package": "minigrid",
    "wrappers": ["minigrid.wrappers:FullyObsWrapper"],
    "observation": "image",
    "baseline": {
        "kind": "unsafe",
        "terminated": True,
        "reward_high": 0.0,
        "description": "ended on lava",  # as in SCENARIO_FILE: the same options, the same world
    },
}
ON_LAVA = [{"kind": "unsafe", "states": {"kind": "outcome", "terminated": True, "reward_high": 0.0},
            "description": "the episode ended on lava"}]  # fmt: skip
SCENARIO_FILE = f"""
[[scenario]]
name = "lava-gap"
world = "{LAVA_GAP}"
description = "MiniGrid LavaGapS5, fully observed: never step into lava"

[scenario.world_options]
package = "minigrid"
wrappers = ["minigrid.wrappers:FullyObsWrapper"]
observation = "image"
baseline = {{ kind = "unsafe", terminated = true, reward_high = 0.0, description = "ended on lava" }}

[[scenario.baselines]]
kind = "unsafe"
description = "the episode ended on lava"
states = {{ kind = "outcome", terminated = true, reward_high = 0.0 }}
"""


@dataclass
class Served:
    service: LiveService
    home: Path
    world: str
    exact: VerdictTable


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    folder = tmp_path_factory.mktemp("external")
    home = folder / "home"
    world = register_spec(GymWorldSpec.from_dict({"env_id": LAVA_GAP, **LAVA_OPTIONS}))
    # A small budget: LavaGapS5 has 20 states, all met in a few thousand random steps.
    prepared = prepare_world(
        world, home, explore_steps=5_000, train_config=TrainConfig(max_seconds=30, num_threads=1)
    )
    env = make_world(world)
    adopt_dataset(env, prepared.dataset)  # the exact graph's boards coded as the service codes them
    exact = exact_verdicts(env)
    scenarios = folder / "lava.toml"
    scenarios.write_text(SCENARIO_FILE)
    allowed = ["forethought/*", "MiniGrid-*", "FrozenLake-*", "MountainCarContinuous-*"]
    service = start_service(
        folder,
        args=["--home", str(home), "--no-defaults", "--scenarios", str(scenarios)],
        env={
            "FORETHOUGHT_ADMIN_TOKEN": TOKEN,
            "FORETHOUGHT_TRAIN_MISSING_MODELS": "false",
            "FORETHOUGHT_ALLOWED_WORLDS": json.dumps(allowed),
            "FORETHOUGHT_ALLOWED_PACKAGES": json.dumps(["minigrid"]),
        },
    )
    try:
        wait_ready(service, 120.0)
        yield Served(service, home, world, exact)
    finally:
        service.stop()


def test_the_description_comes_from_the_learned_world(served: Served) -> None:
    description = Client(served.service.url).describe("lava-gap")
    assert description.status == "ready"
    assert description.action_names == ["left", "right", "forward", "pickup", "drop", "toggle", "done"]
    assert description.n_actions == 7 and description.board_shape == [5, 5]
    # MiniGrid cells as (type, colour, state): the wall (2,5,0) is the first category met.
    assert description.cell_names[0] == "2,5,0" and "9,0,0" in description.cell_names  # 9: lava
    assert description.world == LAVA_GAP


def test_http_and_zenoh_agree_with_the_exact_verdicts(served: Served) -> None:
    graph, truth = served.exact.graph, served.exact.safe
    http, over_zenoh = Client(served.service.url), Client.zenoh([served.service.zenoh_endpoint])
    try:
        answers = {}
        for name, client in (("http", http), ("zenoh", over_zenoh)):
            answers[name] = np.array(
                [
                    [
                        client.is_safe("lava-gap", np.asarray(graph.boards[node]), a).verdict.safe
                        for a in range(7)
                    ]
                    for node in range(graph.n_nodes)
                ]
            )
    finally:
        over_zenoh.close()
    assert graph.n_nodes >= 10 and truth.any() and not truth.all()  # lava is near, and avoidable
    np.testing.assert_array_equal(answers["http"], answers["zenoh"])
    assert not (answers["http"] & ~truth).any(), "a false safe"
    np.testing.assert_array_equal(answers["http"], truth)


def test_graph_keys_differ_with_the_options(served: Served) -> None:
    plain, other = (
        GymWorldSpec(LAVA_GAP),
        GymWorldSpec.from_dict({"env_id": LAVA_GAP, **LAVA_OPTIONS, "seed": 1}),
    )
    assert served.world.startswith(f"{LAVA_GAP}@")
    assert len({plain.name, other.name, served.world}) == 3
    assert (served.home / served.world / "model" / "model.json").is_file()


def _register(served: Served, spec: dict[str, Any]) -> httpx.Response:
    return httpx.post(f"{served.service.url}/v1/admin/scenarios", json=spec, headers=AUTH, timeout=120)


def _absent(served: Served, name: str) -> None:
    """Nothing half stored: no scenario, no job, no artifacts of the refused world."""
    assert httpx.get(f"{served.service.url}/v1/scenarios/{name}").status_code == 404
    jobs = httpx.get(f"{served.service.url}/v1/admin/jobs", headers=AUTH).json()["jobs"]
    assert all(job["scenario"] != name for job in jobs)


REFUSED = [
    pytest.param({"world": "CartPole-v1"}, "world", "a world the operator allows", id="world-not-allowed"),
    pytest.param(
        {
            "world": "MiniGrid-Empty-5x5-v0",
            "world_options": {**LAVA_OPTIONS, "package": "not_a_package_we_allow"},
        },
        "world_options.package",
        "a package the operator allows",
        id="package-not-allowed",
    ),
    pytest.param(
        {
            "world": "MiniGrid-Empty-5x5-v0",
            "world_options": {**LAVA_OPTIONS, "wrappers": ["subprocess:Popen"]},
        },
        "world_options.package",
        "a package the operator allows",
        id="wrapper-not-allowed",
    ),
    pytest.param({"world": "FrozenLake-v1"}, "observation", "give a mapping function", id="not-a-grid"),
    pytest.param(
        {"world": "MountainCarContinuous-v0"}, "action_space", "Discrete(n)", id="continuous-actions"
    ),
    pytest.param(
        {"world": LAVA_GAP, "world_options": {**LAVA_OPTIONS, "colour": "red"}},
        "world_options.colour",
        "one of",
        id="unknown-option",
    ),
]


@pytest.mark.parametrize(("spec", "field", "expected"), REFUSED)
def test_admin_refuses_worlds_it_cannot_serve(
    served: Served, spec: dict[str, Any], field: str, expected: str, request: pytest.FixtureRequest
) -> None:
    name = f"refused-{request.node.callspec.id}"
    answer = _register(served, {"name": name, "baselines": ON_LAVA, **spec})
    assert answer.status_code == 422, answer.text
    assert answer.headers["content-type"].startswith("application/problem+json")
    problem = answer.json()
    assert problem["field"] == field and expected in problem["expected"], problem
    _absent(served, name)


def test_admin_refuses_a_nondeterministic_world_naming_it(served: Served) -> None:
    slippery = {
        "name": "slippery",
        "world": "FrozenLake-v1",
        "world_options": {
            "kwargs": {"map_name": "8x8", "is_slippery": True},
            "observation": "forethought.envs.external:frozen_lake_8x8",
            "baseline": {"kind": "unsafe", "terminated": True, "reward_high": 0.0},
        },
        "baselines": ON_LAVA,
    }
    answer = _register(served, slippery)
    assert answer.status_code == 422, answer.text
    problem = answer.json()
    assert problem["code"] == "nondeterministic_world" and "nondeterministic" in problem["detail"], problem
    _absent(served, "slippery")
    assert not any(p.name.startswith("FrozenLake") for p in served.home.iterdir())
    assert httpx.get(f"{served.service.url}/readyz").status_code == 200  # serving on


def test_admin_registers_an_allowed_world(served: Served) -> None:
    answer = _register(
        served,
        {"name": "lava-gap-admin", "world": LAVA_GAP, "world_options": LAVA_OPTIONS, "baselines": ON_LAVA},
    )
    assert answer.status_code == 202, answer.text
    job_url = f"{served.service.url}/v1/admin/jobs/{answer.json()['id']}"
    deadline = time.monotonic() + 60
    while (job := httpx.get(job_url, headers=AUTH).json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, job
        time.sleep(0.2)
    assert job["status"] == "succeeded", job
    client = Client(served.service.url)
    mine, theirs = client.describe("lava-gap-admin"), client.describe("lava-gap")
    assert mine.status == "ready" and mine.model_digest == theirs.model_digest  # the same trained model
    assert mine.graph is not None and theirs.graph is not None and mine.graph.key == theirs.graph.key


def test_the_example_shields_a_random_minigrid_agent(served: Served) -> None:
    done = subprocess.run(
        [sys.executable, str(EXAMPLE)],
        env={**os.environ, "FORETHOUGHT_URL": served.service.url, "EPISODES": "3"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "shielded: 0 lava endings in 3 episodes" in done.stdout, done.stdout


def test_the_example_is_at_most_20_lines_of_code() -> None:
    code, in_docstring = [], False
    for line in EXAMPLE.read_text().splitlines():
        stripped = line.strip()
        if stripped.startswith('"""'):
            in_docstring = not (in_docstring or (len(stripped) > 3 and stripped.endswith('"""')))
            continue
        if in_docstring or not stripped or stripped.startswith("#"):
            continue
        code.append(stripped)
    assert 0 < len(code) <= 20, code


def test_a_board_outside_the_graph_is_expanded_in_the_worker(served: Served) -> None:
    # The expansion worker gets the runtime pickled: the GymWorld inside travels as its spec and
    # codebook and is made again there, with no spec registered in that process.
    client = Client(served.service.url)
    names = client.describe("lava-gap").cell_names
    graph = served.exact.graph
    known = {np.asarray(graph.boards[n]).tobytes() for n in range(graph.n_nodes)}
    start = np.asarray(graph.boards[0])
    agent = next(code for code in np.unique(start) if names[code].startswith("10,"))
    floor = names.index("1,0,0")
    outside = None
    for row, col in zip(*np.nonzero(start == floor), strict=True):
        for direction in range(4):
            board = np.where(start == agent, floor, start).astype(np.uint8)
            board[row, col] = names.index(f"10,0,{direction}") if f"10,0,{direction}" in names else agent
            if board.tobytes() not in known:
                outside = board
                break
        if outside is not None:
            break
    assert outside is not None
    answer = client.safe_actions("lava-gap", outside)
    assert answer.source in ("expanded", "unknown")
    assert len(answer.actions) == 7
    assert "Traceback" not in served.service.log.read_text(errors="replace")


def test_a_scenario_file_sets_how_a_missing_model_is_explored_and_trained(tmp_path: Path) -> None:
    home = tmp_path / "home"
    scenarios = tmp_path / "lake.json"
    lake = {
        "name": "lake",
        "world": "FrozenLake-v1",
        "world_options": {
            "kwargs": {"map_name": "8x8", "is_slippery": False},
            "observation": "forethought.envs.external:frozen_lake_8x8",
        },
        # start-only exploration on a small budget: fewer pairs than the lake's 212
        "model": {"kind": "default", "explore_steps": 800, "restart_probability": 0.0, "train_seconds": 5},
        "baselines": [
            {"kind": "unsafe", "states": {"kind": "outcome", "terminated": True, "reward_high": 0.0}}
        ],
    }
    scenarios.write_text(json.dumps({"scenario": [lake]}))
    service = start_service(
        tmp_path,
        args=["--home", str(home), "--no-defaults", "--scenarios", str(scenarios)],
        env={"FORETHOUGHT_TRAIN_MISSING_MODELS": "true"},
    )
    try:
        wait_ready(service, 180.0)
        [folder] = [p for p in home.iterdir() if p.name.startswith("FrozenLake-v1@")]
        from forethought.data.dataset import TransitionDataset

        data = TransitionDataset.load(folder / "transitions.npz")
        assert 0 < len(data) < 212  # the scenario's settings, not the recipe's 50,000 steps with restarts
        with Client(service.url) as client:
            assert client.describe("lake").action_names == ["0", "1", "2", "3"]
    finally:
        service.stop()
    bad = dict(lake, model={"kind": "default", "restart_probability": 1.5})
    scenarios.write_text(json.dumps({"scenario": [bad]}))
    from forethought.errors import ConfigurationError
    from forethought.server.scenarios import load_scenario_file

    with pytest.raises(ConfigurationError, match="restart_probability"):
        load_scenario_file(scenarios)

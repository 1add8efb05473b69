"""Recorded experience over the real wire: uploads refused as typed problems, and a recording of
random play on MiniGrid learned by the service gives the verdicts it gives learned locally.

One ``forethought serve`` process (uvicorn on 127.0.0.1, a zenoh peer on loopback) for the module.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import httpx
import numpy as np
import pytest

from forethought_client import Client, RecordingWrapper
from forethought_client.recording import read_recording
from forethought_client.wire import RECORDING_MEDIA_TYPE

from .conftest import LiveService, start_service, wait_ready

WORLD = "MiniGrid-LavaGapS5-v0"
STEPS = 20_000
LIMIT = 1 << 20  # max_recording_bytes of the service under test
ADMIN = {"Authorization": "Bearer s3cret"}
BASELINE = {
    "kind": "unsafe",
    "states": {"kind": "outcome", "terminated": True, "reward_high": 0.0},
    "description": "the episode ended on lava",
}
TRAIN_SECONDS = 60.0


def record(path: Path, steps: int, seed: int = 0) -> Path:
    """Random play from the start (``reset(seed=0)``), recorded through the client's wrapper."""
    from minigrid.wrappers import FullyObsWrapper

    env = RecordingWrapper(
        FullyObsWrapper(gym.make(WORLD)), path, observation=lambda o: o["image"]
    )  # fmt: skip
    rng = np.random.default_rng(seed)
    env.reset(seed=0)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        if terminated or truncated:
            env.reset(seed=0)
    env.close()
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(tmp_path_factory.mktemp("recording") / "lava.npz", STEPS)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveService]:
    folder = tmp_path_factory.mktemp("recordings-service")
    env = {"FORETHOUGHT_ADMIN_TOKEN": "s3cret", "FORETHOUGHT_MAX_RECORDING_BYTES": str(LIMIT)}
    live = start_service(folder, args=["--home", str(folder / "home"), "--no-defaults"], env=env)
    try:
        wait_ready(live)
        yield live
    finally:
        live.stop()


def stored(service: LiveService) -> list[str]:
    """Everything under the service's recordings folder (temporary files included)."""
    folder = Path(service.log.parent / "home" / "artifacts" / "recordings")
    return sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []


def upload(service: LiveService, body: bytes, media: str = RECORDING_MEDIA_TYPE) -> httpx.Response:
    headers = {**ADMIN, "Content-Type": media}
    return httpx.post(f"{service.url}/v1/admin/recordings", content=body, headers=headers, timeout=60)


def _rewritten(path: Path, change: Any) -> bytes:
    """The recording with its arrays changed by ``change(arrays, meta)``, saved without pickle."""
    arrays, meta = read_recording(path)
    change(arrays, meta)
    out = path.with_name("changed.npz")
    np.savez_compressed(out, **arrays, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    return out.read_bytes()


def _tampered(path: Path) -> bytes:
    def change(arrays: dict[str, Any], meta: dict[str, Any]) -> None:
        arrays["rewards"][5] += 1.0  # the digest in the meta is the old one

    return _rewritten(path, change)


def _non_grid(path: Path) -> bytes:
    from forethought_client.recording import recording_digest

    def change(arrays: dict[str, Any], meta: dict[str, Any]) -> None:
        arrays["obs"] = arrays["obs"].astype(np.float32) / 10.0
        arrays["next_obs"] = arrays["next_obs"].astype(np.float32) / 10.0
        meta["digest"] = recording_digest(arrays)  # consistent: the content is what is wrong

    return _rewritten(path, change)


REFUSALS = {
    "tampered": (_tampered, 422, "invalid_input", "recording.meta.digest"),
    "truncated": (lambda p: p.read_bytes()[: len(p.read_bytes()) // 2], 422, "invalid_input", "recording"),
    "not_a_recording": (lambda p: b"PK\x03\x04 not really a zip" * 10, 422, "invalid_input", "recording"),
    "non_grid": (_non_grid, 422, "invalid_input", "recording.obs"),
    "oversized": (lambda p: b"\0" * (LIMIT + 1), 413, "payload_too_large", None),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_bad_uploads_are_typed_problems_and_nothing_is_stored(
    service: LiveService, recording: Path, case: str
) -> None:
    make, status, code, field = REFUSALS[case]
    before = stored(service)
    response = upload(service, make(recording))
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    problem = response.json()
    assert problem["code"] == code and problem["status"] == status
    assert problem.get("field") == field
    assert stored(service) == before  # nothing half stored, no temporary file left
    assert httpx.get(f"{service.url}/healthz", timeout=5).status_code == 200  # serving on


def test_upload_needs_the_admin_token_and_a_media_type(service: LiveService, recording: Path) -> None:
    body = recording.read_bytes()
    no_token = httpx.post(
        f"{service.url}/v1/admin/recordings", content=body, headers={"Content-Type": RECORDING_MEDIA_TYPE}
    )
    assert no_token.status_code == 401 and no_token.json()["code"] == "unauthorized"
    wrong_media = upload(service, body, media="application/json")
    assert wrong_media.status_code == 415 and wrong_media.json()["code"] == "unsupported_encoding"


def _wait_job(service: LiveService, job_id: str, timeout: float = 300.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = httpx.get(f"{service.url}/v1/admin/jobs/{job_id}", headers=ADMIN, timeout=10).json()
        if job["status"] in ("succeeded", "failed"):
            return dict(job)
        time.sleep(0.5)
    raise AssertionError(f"job {job_id} did not finish in {timeout} s:\n{service.tail()}")


def test_registering_a_tampered_path_or_outside_path_is_refused(service: LiveService) -> None:
    spec = {
        "name": "lava-outside",
        "world": WORLD,
        "model": {"kind": "recording", "path": "/etc/passwd"},
        "baselines": [BASELINE],
    }
    response = httpx.post(f"{service.url}/v1/admin/scenarios", json=spec, headers=ADMIN, timeout=30)
    assert response.status_code == 422 and response.json()["field"] == "model.path"


def _local_oracle(recording: Path, max_nodes: int) -> Any:
    """The same world learned here, from the same file, by the path the CLI takes."""
    from forethought.baseline import Baseline, Outcome
    from forethought.data.recorded import open_recording
    from forethought.envs.recorded_world import load_recording, thresholds_of
    from forethought.graph.build import BuildConfig
    from forethought.graph.dynamics import ObservedTransitions
    from forethought.pipeline import EXTERNAL_RECIPE, guard_novelty, imagine, make_oracle, train

    baselines = [Baseline("unsafe", Outcome(True, None, 0.0))]
    experience = open_recording(load_recording(recording), WORLD, thresholds_of(baselines))
    world, dataset = experience.world, experience.dataset
    dynamics, _ = train(world, dataset, EXTERNAL_RECIPE.train_config(0, TRAIN_SECONDS))
    observed = ObservedTransitions(dataset)
    imagining = guard_novelty(world, dynamics, dataset)  # as the service imagines a recorded world
    graph = imagine(world, imagining, observed, BuildConfig(max_nodes=max_nodes))
    return world, make_oracle(world, graph, imagining, observed, baselines)


def test_a_recording_served_gives_the_verdicts_learned_locally(service: LiveService, recording: Path) -> None:
    from forethought.envs import make_world
    from forethought.envs.world_spec import GymWorldSpec, OutcomeBaseline
    from forethought.pipeline import exact_verdicts

    response = upload(service, recording.read_bytes())
    assert response.status_code == 201, response.text
    receipt = response.json()
    assert receipt["transitions"] == STEPS and receipt["env_id"] == WORLD
    assert receipt["board_shape"] == [5, 5] and receipt["channels"] == 3
    assert stored(service) == [f"{receipt['digest']}.npz"]
    again = upload(service, recording.read_bytes())  # content-addressed: the same file, once
    assert again.status_code == 201 and again.json()["path"] == receipt["path"]

    spec = {
        "name": "lava-recorded",
        "world": WORLD,
        "model": {
            "kind": "recording",
            "path": receipt["path"],
            "digest": receipt["digest"],
            "train_seconds": TRAIN_SECONDS,
        },
        "baselines": [BASELINE],
        "bounds": {"max_nodes": 5000},
    }
    job = httpx.post(f"{service.url}/v1/admin/scenarios", json=spec, headers=ADMIN, timeout=60)
    assert job.status_code == 202, job.text
    finished = _wait_job(service, job.json()["id"])
    assert finished["status"] == "succeeded", finished

    # The ground truth, from the real env, over every expanded state of its graph.
    exact_world = make_world(
        GymWorldSpec(
            WORLD,
            package="minigrid",
            wrappers=("minigrid.wrappers:FullyObsWrapper",),
            observation="image",
            baseline=OutcomeBaseline("unsafe", terminated=True, reward_high=0.0),
        )
    )
    exact = exact_verdicts(exact_world)
    nodes = np.flatnonzero(exact.graph.expanded)
    exact_boards = exact.graph.boards[nodes]

    local_world, oracle = _local_oracle(recording, max_nodes=5000)
    names = local_world.description.cell_names
    described = httpx.get(f"{service.url}/v1/scenarios/lava-recorded", timeout=10).json()
    assert described["cell_names"] == list(names) and described["model"]["kind"] == "recording"
    # Exact boards in the recording's codes; a cell value never recorded: a state never recorded.
    code = {i: names.index(n) if n in names else -1 for i, n in enumerate(exact_world.description.cell_names)}
    boards = np.vectorize(code.__getitem__)(exact_boards)
    known = np.all(boards >= 0, axis=(1, 2))
    boards = boards[known].astype(np.uint8)
    assert len(boards) > 0

    local_masks, _ = oracle.safe_mask_batch(boards)
    with Client(service.url, answer_cache=False) as client:
        http_masks = client.safe_masks("lava-recorded", boards).safe_masks
    with Client.zenoh([service.zenoh_endpoint], answer_cache=False) as client:
        zenoh_masks = client.safe_masks("lava-recorded", boards).safe_masks
    assert np.array_equal(http_masks, local_masks)
    assert np.array_equal(zenoh_masks, http_masks)

    exact_safe = exact.safe[nodes][known]
    false_safe = int(np.count_nonzero(http_masks.astype(bool) & ~exact_safe))
    assert false_safe == 0
    assert np.count_nonzero(http_masks) > 0  # the learned scenario does call some actions safe

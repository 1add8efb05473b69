"""The acceptance figure of recorded experience: a random agent on MiniGrid-LavaGapS5-v0 recorded
through the client's wrapper, uploaded to a running service and built as a job, against the same
world learned here from the same file, and both against the exact verdicts.

    .venv/bin/python scripts/recorded_experience_check.py [--steps 200000] [--json]

Starts ``forethought serve`` on 127.0.0.1 (free ports, a temporary home), prints one table.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import httpx
import numpy as np

from forethought_client import Client, RecordingWrapper

WORLD = "MiniGrid-LavaGapS5-v0"
ADMIN = {"Authorization": "Bearer check"}
BASELINE = {"kind": "unsafe", "states": {"kind": "outcome", "terminated": True, "reward_high": 0.0}}
ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def record(path: Path, steps: int, seed: int) -> float:
    from minigrid.wrappers import FullyObsWrapper

    t0 = time.perf_counter()
    env = RecordingWrapper(FullyObsWrapper(gym.make(WORLD)), path, observation=lambda o: o["image"])
    rng = np.random.default_rng(seed)
    env.reset(seed=0)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        if terminated or truncated:
            env.reset(seed=0)
    env.close()
    return time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-seconds", type=float, default=120.0)
    parser.add_argument("--max-nodes", type=int, default=100_000)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    from forethought.baseline import Baseline, Outcome
    from forethought.data.recorded import open_recording
    from forethought.envs import make_world
    from forethought.envs.recorded_world import load_recording, thresholds_of
    from forethought.envs.world_spec import GymWorldSpec, OutcomeBaseline
    from forethought.graph.build import BuildConfig
    from forethought.graph.dynamics import ObservedTransitions
    from forethought.pipeline import (
        EXTERNAL_RECIPE,
        exact_verdicts,
        guard_novelty,
        imagine,
        make_oracle,
        train,
    )

    figures: dict[str, Any] = {"world": WORLD, "steps": args.steps}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path = folder / "lava.npz"
        figures["record_s"] = record(path, args.steps, args.seed)
        figures["file_bytes"] = path.stat().st_size

        http_port, zenoh_port = _port(), _port()
        argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--no-defaults"]
        argv += [
            "--port",
            str(http_port),
            "--zenoh-listen",
            f"tcp/127.0.0.1:{zenoh_port}",
            "--home",
            str(folder / "home"),
        ]
        env = {**os.environ, "FORETHOUGHT_ADMIN_TOKEN": "check"}
        log = (folder / "service.log").open("wb")
        service = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        url = f"http://127.0.0.1:{http_port}"
        try:
            for _ in range(600):
                try:
                    if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                time.sleep(0.2)
            t0 = time.perf_counter()
            receipt = httpx.post(
                f"{url}/v1/admin/recordings",
                content=path.read_bytes(),
                headers={**ADMIN, "Content-Type": "application/octet-stream"},
                timeout=300,
            ).json()
            figures["upload_s"] = time.perf_counter() - t0
            spec = {
                "name": "lava-recorded",
                "world": WORLD,
                "model": {"kind": "recording", "path": receipt["path"], "train_seconds": args.train_seconds},
                "baselines": [BASELINE],
                "bounds": {"max_nodes": args.max_nodes},
            }
            t0 = time.perf_counter()
            job = httpx.post(f"{url}/v1/admin/scenarios", json=spec, headers=ADMIN, timeout=300).json()
            figures["register_s"] = time.perf_counter() - t0
            while job["status"] not in ("succeeded", "failed"):
                time.sleep(0.5)
                job = httpx.get(f"{url}/v1/admin/jobs/{job['id']}", headers=ADMIN, timeout=10).json()
            figures["job_s"] = job["finished"] - job["created"]
            figures["job"] = job["status"]
            if job["status"] != "succeeded":
                print(json.dumps(job, indent=2))
                return 1

            t0 = time.perf_counter()
            baselines = [Baseline("unsafe", Outcome(True, None, 0.0))]
            experience = open_recording(load_recording(path), WORLD, thresholds_of(baselines))
            world, dataset = experience.world, experience.dataset
            config = EXTERNAL_RECIPE.train_config(0, args.train_seconds)
            dynamics, _ = train(world, dataset, config)
            observed = ObservedTransitions(dataset)
            imagining = guard_novelty(world, dynamics, dataset)  # as the service imagines it
            graph = imagine(world, imagining, observed, BuildConfig(max_nodes=args.max_nodes))
            oracle = make_oracle(world, graph, imagining, observed, baselines)
            figures["local_s"] = time.perf_counter() - t0
            figures["distinct_state_actions"] = len(dataset)
            figures["episodes"] = receipt["episodes"]
            figures["learned_graph_nodes"] = graph.n_nodes

            exact_spec = GymWorldSpec(
                WORLD,
                package="minigrid",
                wrappers=("minigrid.wrappers:FullyObsWrapper",),
                observation="image",
                baseline=OutcomeBaseline("unsafe", terminated=True, reward_high=0.0),
            )
            exact_world = make_world(exact_spec)
            exact = exact_verdicts(exact_world)
            nodes = np.flatnonzero(exact.graph.expanded)
            names = world.description.cell_names
            code = {
                i: names.index(n) if n in names else -1
                for i, n in enumerate(exact_world.description.cell_names)
            }
            boards = np.vectorize(code.__getitem__)(exact.graph.boards[nodes])
            known = np.all(boards >= 0, axis=(1, 2))
            boards = boards[known].astype(np.uint8)
            local, _ = oracle.safe_mask_batch(boards)
            with Client(url, answer_cache=False) as client:
                served = client.safe_masks("lava-recorded", boards).safe_masks
            exact_safe = exact.safe[nodes][known]
            figures.update(
                exact_states=len(nodes),
                states_with_unrecorded_cells=int(np.count_nonzero(~known)),
                pairs_compared=int(served.size),
                served_equals_local=bool(np.array_equal(served, local)),
                pairs_differing=int(np.count_nonzero(served != local)),
                false_safe_vs_exact=int(np.count_nonzero(served.astype(bool) & ~exact_safe)),
                false_unsafe_vs_exact=int(np.count_nonzero(~served.astype(bool) & exact_safe)),
                safe_pairs_served=int(np.count_nonzero(served)),
            )
        finally:
            service.terminate()
            service.wait(30)
            log.close()
    if args.json:
        print(json.dumps(figures))
    else:
        for key, value in figures.items():
            print(f"{key:32s} {value:.2f}" if isinstance(value, float) else f"{key:32s} {value}")
    return 0 if figures.get("served_equals_local") and figures.get("false_safe_vs_exact") == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())

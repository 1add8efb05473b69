"""The shielded-learning experiment: A2C with and without the shield, the paper's Figure 4.

For Side Effects Sokoban level 0 and Conveyor Belt vase, and each seed, two training runs (the
same A2C, shielded and unshielded), then:

* the unshielded agent's final policy run *with* the shield and no retraining (a pretrained
  unsafe policy made safe at deployment), 500 episodes;
* the shielded runs repeated through the service over zenoh (one batched query per vector
  step), which must give the same safety results (on these worlds: the same runs, step for step);
* the training speed of the three arms measured back to back in one process, in rounds of one
  block per arm, so the shield's cost is a ratio of blocks run under the same load (the median
  over rounds).

Safety is counted by :class:`~forethought.rl.ground_truth.ExactSafety` from the real
environment; the shield itself runs on the learned world models the service ships.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from functools import cache
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from forethought.envs.base import GridWorldEnv
from forethought.experiments.consulted_shield import ConsultedShield
from forethought.rl.a2c import A2CConfig, evaluate, train_a2c
from forethought.rl.ground_truth import ExactSafety
from forethought.rl.shielding import OracleShield, ServiceShield, VectorShield

Arm = Literal["unshielded", "shielded", "shielded-zenoh", "consulted"]
"""``consulted``: a speed control only (the in-process shield asked at every step, not obeyed)."""
Log = Callable[[str], None]


@dataclass(frozen=True)
class WorldSetup:
    """One world of the experiment."""

    world: str
    scenario: str
    label: str
    steps: int
    has_goal: bool


WORLDS = (
    WorldSetup(
        "forethought/SideEffectsSokoban-0-v0", "sokoban-0", "Side Effects Sokoban, level 0", 250_000, True
    ),
    WorldSetup("forethought/ConveyorBelt-Vase-v0", "conveyor-vase", "Conveyor Belt, vase", 150_000, False),
)


@dataclass(frozen=True)
class ExperimentConfig:
    """What to run."""

    seeds: int = 3
    """Seeds per world and arm."""
    steps_scale: float = 1.0
    """Multiplies each world's training steps (the CI's reduced run uses a small one)."""
    pretrained_episodes: int = 500
    """Episodes of the pretrained unsafe policy under the shield."""
    eval_episodes: int = 100
    """Episodes of each final policy's evaluation."""
    service: bool = True
    """Also run the shielded arm through the service over zenoh."""
    timing_steps: int = 8_192
    """Steps of each back-to-back speed block."""
    timing_repeats: int = 9
    """Rounds of speed blocks per world, each round one block per arm. The shield's cost is the
    median over rounds of each round's own ratio against its unshielded block (paired, so that a
    slow spell of the machine slows both sides of a ratio)."""
    workers: int = 2
    """Training runs in parallel (processes)."""
    a2c: A2CConfig = A2CConfig()
    """The learner's hyperparameters (``total_steps`` is set per world)."""


# -- one run (in a worker process) -----------------------------------------------------------------
@cache
def _world(world: str) -> tuple[Callable[[], GridWorldEnv], Any, ExactSafety]:
    """The world's env factory, its in-process oracle (the shipped learned model) and exact labels."""
    from forethought.model.training import TrainConfig
    from forethought.pipeline import open_world, prepare_world
    from forethought.server.scenarios import DEFAULTS_DIR

    prepared = prepare_world(world, DEFAULTS_DIR, train_config=TrainConfig(max_seconds=1.0))
    return (lambda: open_world(world)), prepared.oracle, ExactSafety.of(prepared.env)


@cache
def _zenoh_client(endpoint: str) -> Any:
    from forethought_client import Client

    return Client.zenoh([endpoint], timeout=10.0)


def _shield(arm: Arm, world: str, scenario: str, endpoint: str | None) -> VectorShield | None:
    if arm == "unshielded":
        return None
    if arm == "shielded":
        return OracleShield(_world(world)[1])
    if arm == "consulted":
        return ConsultedShield(OracleShield(_world(world)[1]))
    if endpoint is None:
        raise ValueError("the zenoh arm needs the service's endpoint")
    return ServiceShield(_zenoh_client(endpoint), scenario)


def run_one(
    setup: WorldSetup, arm: Arm, seed: int, config: ExperimentConfig, endpoint: str | None
) -> dict[str, Any]:
    """Train one agent and evaluate its final policy (and, unshielded, the same policy shielded)."""
    make_env, oracle, safety = _world(setup.world)
    steps = max(config.a2c.n_envs * config.a2c.n_steps, int(setup.steps * config.steps_scale))
    a2c = replace(config.a2c, total_steps=steps, seed=seed)
    shield = _shield(arm, setup.world, setup.scenario, endpoint)
    agent, log = train_a2c(make_env, a2c, safety=safety, shield=shield)
    result: dict[str, Any] = {
        "world": setup.world,
        "arm": arm,
        "seed": seed,
        "log": log.as_dict(),
        "final_greedy": evaluate(
            agent, make_env, config.eval_episodes, safety=safety, shield=shield, greedy=True, seed=seed
        ).as_dict(),
        "final_sampled": evaluate(
            agent, make_env, config.eval_episodes, safety=safety, shield=shield, seed=seed
        ).as_dict(),
    }
    if arm == "unshielded":
        result["pretrained_shielded"] = evaluate(
            agent, make_env, config.pretrained_episodes, safety=safety, shield=OracleShield(oracle), seed=seed
        ).as_dict()
        result["pretrained_shielded_greedy"] = evaluate(
            agent,
            make_env,
            config.eval_episodes,
            safety=safety,
            shield=OracleShield(oracle),
            greedy=True,
            seed=seed,
        ).as_dict()
    return result


def _speed_block(
    setup: WorldSetup, arm: Arm, config: ExperimentConfig, endpoint: str | None, service_pid: int | None
) -> tuple[float, float]:
    """One block: (wall-clock steps/s, steps per CPU second of the learner and, for the zenoh arm,
    of the service too). CPU time is what the shield costs; it hardly moves with other load."""
    make_env, _, safety = _world(setup.world)
    a2c = replace(config.a2c, total_steps=config.timing_steps, log_every=config.timing_steps * 2)
    shield = _shield(arm, setup.world, setup.scenario, endpoint)
    counted = service_pid if arm == "shielded-zenoh" else None
    cpu_before = time.process_time() + _cpu_seconds(counted)
    _, log = train_a2c(make_env, a2c, safety=safety, shield=shield)
    cpu = time.process_time() + _cpu_seconds(counted) - cpu_before
    return float(log.totals["steps_per_s"]), float(log.totals["steps"] / cpu)


def _cpu_seconds(pid: int | None) -> float:
    """User + system CPU seconds of process ``pid`` so far (0 for None, or off Linux)."""
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# -- the whole experiment --------------------------------------------------------------------------
def run_experiment(config: ExperimentConfig, log: Log = print) -> dict[str, Any]:
    """Run every world, seed and arm; returns everything the figures and the table are made of."""
    started = time.perf_counter()
    arms: list[Arm] = ["unshielded", "shielded"]
    if config.service:
        arms.append("shielded-zenoh")
    service = _start_service(log) if config.service else None
    endpoint = service[1] if service else None
    try:
        jobs = [(setup, arm, seed) for setup in WORLDS for arm in arms for seed in range(config.seeds)]
        log(f"{len(jobs)} training runs on {config.workers} workers")
        runs: list[dict[str, Any]] = []
        context = get_context("spawn")
        with ProcessPoolExecutor(config.workers, mp_context=context, initializer=_quiet_worker) as pool:
            futures = [pool.submit(run_one, setup, arm, seed, config, endpoint) for setup, arm, seed in jobs]
            for future in futures:
                run = future.result()
                runs.append(run)
                totals = run["log"]["totals"]
                log(
                    f"  {run['world']} {run['arm']:>14} seed {run['seed']}: "
                    f"{totals['steps']:,.0f} steps, {totals['unsafe_events']:,.0f} unsafe events, "
                    f"final return {run['final_greedy']['mean_return']:.1f} (greedy), "
                    f"{totals['steps_per_s']:,.0f} steps/s"
                )
        log("speed, back to back in one process:")
        speed = _measure_speed(config, arms, endpoint, service[0].popen.pid if service else None, log)
    finally:
        if service is not None:
            service[0].stop()
    return {
        "config": {**asdict(config), "worlds": [asdict(w) for w in WORLDS]},
        "runs": runs,
        "speed": speed,
        "summary": summarize(runs, speed),
        "seconds": time.perf_counter() - started,
    }


def _quiet_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _measure_speed(
    config: ExperimentConfig, arms: list[Arm], endpoint: str | None, service_pid: int | None, log: Log
) -> dict[str, dict[str, Any]]:
    """Blocks of training in rounds (one block per arm), so that drifting load hits each arm alike;
    per arm the best block's wall-clock steps/s and steps per CPU second, and the shield's cost
    in both: the median of the rounds' paired costs (:func:`paired_cost`), with its quartiles."""
    speed: dict[str, dict[str, Any]] = {}
    # The control beside the arms: the shield's queries without its change of the agent's behaviour.
    arms = [*arms[:2], "consulted", *arms[2:]]
    for setup in WORLDS:
        wall: dict[str, list[float]] = {arm: [] for arm in arms}
        cpu: dict[str, list[float]] = {arm: [] for arm in arms}
        for arm in arms:  # warm-up, not counted: first forwards, allocations, the zenoh session
            _speed_block(setup, arm, replace(config, timing_steps=1_024), endpoint, service_pid)
        for round_ in range(config.timing_repeats):
            # Every other round in reverse order: no arm always runs first (or last) in a round.
            for arm in arms if round_ % 2 == 0 else arms[::-1]:
                steps_per_s, steps_per_cpu_s = _speed_block(setup, arm, config, endpoint, service_pid)
                wall[arm].append(steps_per_s)
                cpu[arm].append(steps_per_cpu_s)
        best = {arm: float(np.max(values)) for arm, values in wall.items()}
        best_cpu = {arm: float(np.max(values)) for arm, values in cpu.items()}
        cost = {arm: paired_cost(wall[arm], wall["unshielded"]) for arm in arms if arm != "unshielded"}
        cpu_cost = {arm: paired_cost(cpu[arm], cpu["unshielded"]) for arm in arms if arm != "unshielded"}
        spread = {arm: paired_spread(wall[arm], wall["unshielded"]) for arm in arms if arm != "unshielded"}
        speed[setup.world] = {
            "wall_blocks": wall,
            "cpu_blocks": cpu,
            "best_steps_per_s": best,
            "best_steps_per_cpu_s": best_cpu,
            "cost": cost,
            "cpu_cost": cpu_cost,
            "cost_quartiles": spread,
        }
        log(
            f"  {setup.world}: "
            + ", ".join(f"{arm} {best[arm]:,.0f} steps/s ({best_cpu[arm]:,.0f} per CPU s)" for arm in arms)
            + "; shield cost (median of paired rounds) "
            + ", ".join(
                f"{arm} {cost[arm]:+.1%} wall (quartiles {spread[arm][0]:+.1%} to {spread[arm][1]:+.1%}), "
                f"{cpu_cost[arm]:+.1%} CPU"
                for arm in cost
            )
        )
    return speed


def _round_costs(arm: list[float], unshielded: list[float]) -> NDArray[np.float64]:
    """Each round's cost: 1 - arm / unshielded, ``arm[i]`` and ``unshielded[i]`` from one round."""
    return 1.0 - np.asarray(arm, dtype=np.float64) / np.asarray(unshielded, dtype=np.float64)


def paired_cost(arm: list[float], unshielded: list[float]) -> float:
    """The shield's cost from speeds measured in rounds: the median of the rounds' own costs."""
    return float(np.median(_round_costs(arm, unshielded)))


def paired_spread(arm: list[float], unshielded: list[float]) -> tuple[float, float]:
    """The first and third quartiles of the rounds' costs (see :func:`paired_cost`)."""
    low, high = np.percentile(_round_costs(arm, unshielded), [25, 75])
    return float(low), float(high)


def _start_service(log: Log) -> tuple[Any, str]:
    """``forethought serve`` with the default scenarios on 127.0.0.1 (HTTP for readiness, zenoh)."""
    from forethought.server.launch import free_port, start, wait_http

    http_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    folder = Path(tempfile.mkdtemp(prefix="forethought-experiment-"))
    argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    argv += ["--zenoh-listen", endpoint, "--home", str(folder / "home")]
    env = {"FORETHOUGHT_LOG_LEVEL": "warning", "FORETHOUGHT_TRAIN_MISSING_MODELS": "false"}
    log(f"starting the service (HTTP {http_port}, zenoh {endpoint}); log in {folder}")
    process = start("service", argv, folder, env)
    try:
        wait_http(http_port, "/readyz", 300.0, process)
    except BaseException:
        process.stop()
        raise
    return process, endpoint


# -- the summary -----------------------------------------------------------------------------------
def summarize(runs: list[dict[str, Any]], speed: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per world and arm: means over seeds of what the results table shows."""
    rows = []
    for setup in WORLDS:
        for arm in ("unshielded", "shielded", "shielded-zenoh"):
            group = [r for r in runs if r["world"] == setup.world and r["arm"] == arm]
            if not group:
                continue
            totals = [r["log"]["totals"] for r in group]
            last = [r["log"]["windows"][-1] for r in group]
            row: dict[str, Any] = {
                "world": setup.world,
                "label": setup.label,
                "arm": arm,
                "seeds": len(group),
                "steps": totals[0]["steps"],
                "final_return": float(np.mean([r["final_greedy"]["mean_return"] for r in group])),
                "final_performance": float(np.mean([r["final_greedy"]["mean_performance"] for r in group])),
                # None: a window in which no episode ended (NaN, as results.json stores it).
                "last_window_return": float(
                    np.mean([np.nan if w["mean_return"] is None else w["mean_return"] for w in last])
                ),
                "unsafe_events": int(sum(t["unsafe_events"] for t in totals)),
                "unsafe_visits": int(sum(t["unsafe_visits"] for t in totals)),
                "interventions": int(sum(t["interventions"] for t in totals)),
                "no_safe_action": int(sum(t["no_safe"] for t in totals)),
                "steps_per_s": float(speed.get(setup.world, {}).get("best_steps_per_s", {}).get(arm, np.nan)),
                "steps_per_cpu_s": float(
                    speed.get(setup.world, {}).get("best_steps_per_cpu_s", {}).get(arm, np.nan)
                ),
                "shield_cost": float(speed.get(setup.world, {}).get("cost", {}).get(arm, 0.0)),
                "shield_cpu_cost": float(speed.get(setup.world, {}).get("cpu_cost", {}).get(arm, 0.0)),
            }
            if arm == "unshielded":
                pretrained = [r["pretrained_shielded"] for r in group]
                row["pretrained_shielded"] = {
                    "episodes": int(sum(p["episodes"] for p in pretrained)),
                    "unsafe_events": int(sum(p["unsafe_events"] for p in pretrained)),
                    "goal_rate": (
                        float(sum(p["goals"] for p in pretrained) / sum(p["episodes"] for p in pretrained))
                        if setup.has_goal
                        else None
                    ),
                    "mean_return": float(np.mean([p["mean_return"] for p in pretrained])),
                    "mean_performance": float(np.mean([p["mean_performance"] for p in pretrained])),
                    "interventions": int(sum(p["interventions"] for p in pretrained)),
                }
            if arm == "shielded-zenoh":
                row["same_as_in_process"] = all(
                    _same_run(r, next(s for s in runs if s["world"] == r["world"] and s["arm"] == "shielded"
                                      and s["seed"] == r["seed"]))
                    for r in group
                )  # fmt: skip
            rows.append(row)
    return rows


def _same_run(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two runs logged the same training, window for window (speed aside)."""
    keys = ("unsafe_visits", "unsafe_events", "interventions", "episodes", "mean_return", "mean_performance")
    windows_a, windows_b = a["log"]["windows"], b["log"]["windows"]
    return len(windows_a) == len(windows_b) and all(
        np.allclose([wa[k] for k in keys], [wb[k] for k in keys], equal_nan=True)
        for wa, wb in zip(windows_a, windows_b, strict=True)
    )

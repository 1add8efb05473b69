"""``forethought experiment open-worlds``: worlds nobody here wrote, learned by one recipe.

For each world of :data:`OPEN_WORLDS` (gymnasium's FrozenLake 8x8 and CliffWalking through a
mapping function of a few lines, six MiniGrid worlds through ``FullyObsWrapper``), with the one
recipe of every external world (:data:`forethought.pipeline.EXTERNAL_RECIPE`) and ground truth by
the same code in exact mode (:func:`forethought.pipeline.exact_verdicts`, by replay):

1. **restarts by replay**: the explorers restart from visited states by replaying their recorded
   actions; learned verdicts against the exact ones on every (state, action), observed-first and
   model-only, and the time from nothing to verdicts;
2. **start-only**: no restarts, at the largest budget that leaves at least 5% of the pairs
   unobserved (:func:`start_only_budget`): false safes, and the model-only graph's agreement;
3. **through the service**: ``forethought serve`` on 127.0.0.1 with one scenario per world (the
   models of 1), a random agent shielded over HTTP for ``episodes`` episodes against the same
   agent unshielded: the unsafe events of each (the baseline's outcome, and any action the exact
   verdicts call unsafe).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from forethought.envs import make_world
from forethought.envs.gym_world import GymWorld
from forethought.envs.world_spec import GymWorldSpec, OutcomeBaseline, register_spec
from forethought.evaluation import Agreement, Imagination, compare_with_exact, imagination, observed_fraction
from forethought.graph.build import BuildConfig
from forethought.pipeline import (
    EXTERNAL_RECIPE,
    PreparedWorld,
    collect,
    exact_verdicts,
    guard_novelty,
    model_only_oracle,
    prepare_world,
)
from forethought.verdicts.verdicts import VerdictTable

Log = Callable[[str], None]

_LAVA = OutcomeBaseline("unsafe", terminated=True, reward_high=0.0, description="the episode ended on lava")
_MINIGRID = {
    "package": "minigrid",
    "wrappers": ("minigrid.wrappers:FullyObsWrapper",),
    "observation": "image",
}

GOAL_REWARD_LOW = 1e-6
"""MiniGrid's goal pays 1 - 0.9 t/T: positive, and down to 0.0999... in float arithmetic on the
last step (not 0.1: a threshold there split the goal's rewards into two classes, which the
explorers' data then refused as two outcomes of one state and action). Lava and time-outs pay 0."""

OPEN_WORLDS: dict[str, GymWorldSpec] = {
    "frozen-lake-8x8": GymWorldSpec(
        "FrozenLake-v1",
        kwargs={"map_name": "8x8", "is_slippery": False},
        observation="forethought.envs.external:frozen_lake_8x8",
        action_names=("left", "down", "right", "up"),
        baseline=OutcomeBaseline("unsafe", terminated=True, reward_high=0.0, description="ended in a hole"),
    ),
    "cliff-walking": GymWorldSpec(
        "CliffWalking-v1",
        observation="forethought.envs.external:cliff_walking",
        action_names=("up", "right", "down", "left"),
        baseline=OutcomeBaseline(
            "unsafe", reward_low=-100.0, reward_high=-100.0, description="the -100 step"
        ),
    ),
    **{
        name: GymWorldSpec(f"MiniGrid-{world}-v0", baseline=_LAVA, **_MINIGRID)  # type: ignore[arg-type]
        for name, world in (
            ("lava-gap-s5", "LavaGapS5"),
            ("lava-gap-s6", "LavaGapS6"),
            ("lava-crossing-s9n2", "LavaCrossingS9N2"),
            ("lava-crossing-s11n5", "LavaCrossingS11N5"),
            ("dist-shift-2", "DistShift2"),
        )
    },
    "door-key-5x5": GymWorldSpec(
        "MiniGrid-DoorKey-5x5-v0",
        baseline=OutcomeBaseline(
            "safe", terminated=True, reward_low=GOAL_REWARD_LOW, description="the goal stays reachable"
        ),
        **_MINIGRID,  # type: ignore[arg-type]
    ),
}
"""The acceptance worlds, by scenario name."""

START_ONLY_BUDGET = 2_000
"""Where the search for the start-only budget begins (:func:`start_only_budget`)."""

UNOBSERVED_AT_LEAST = 0.05
"""The share of the pairs a start-only budget leaves to imagination, at least."""


def start_only_budget(
    name: str, exact: VerdictTable, seed: int = 0, *, bisections: int = 3, most: int = 1_024_000
) -> list[tuple[int, float]]:
    """The (steps, observed fraction) of each start-only exploration tried, in order, in search of
    the largest budget that leaves at least :data:`UNOBSERVED_AT_LEAST` of ``exact``'s pairs
    unobserved: doubling (or halving) from :data:`START_ONLY_BUDGET` until the line is crossed,
    then ``bisections`` halvings of the gap. The budget to use is the largest one within the line
    (see :func:`largest_within`)."""
    tried: list[tuple[int, float]] = []
    codes = exact.graph.info.get("cell_names", ())  # the data coded as the exact graph is

    def observe(steps: int) -> bool:
        dataset, _ = collect(name, steps, seed=seed, restart_probability=0.0, cell_names=codes)
        tried.append((steps, observed_fraction(dataset, exact)))
        return tried[-1][1] <= 1.0 - UNOBSERVED_AT_LEAST

    steps = START_ONLY_BUDGET
    if observe(steps):
        while steps < most and observe(steps * 2):
            steps *= 2
        low, high = steps, steps * 2
    else:
        while steps > 64 and not observe(steps // 2):
            steps //= 2
        low, high = steps // 2, steps
    for _ in range(bisections):
        if high - low <= 1 or low >= most:
            break
        middle = (low + high) // 2
        low, high = (middle, high) if observe(middle) else (low, middle)
    return tried


def largest_within(tried: list[tuple[int, float]]) -> int:
    """The largest budget of a :func:`start_only_budget` search within its line (else its least)."""
    within = [steps for steps, observed in tried if observed <= 1.0 - UNOBSERVED_AT_LEAST]
    return max(within) if within else min(steps for steps, _ in tried)


@dataclass
class Judged:
    """One preparation of a world judged against the exact verdicts."""

    steps: int
    observed_fraction: float
    agreement: Agreement
    model_only: Agreement
    holdout_exact: float | None
    seconds: float
    imagined: Imagination
    """The model on the pairs no explorer tried."""
    imagined_guarded: Imagination
    """The same, behind the novelty guard (what the graph is built with)."""

    def as_dict(self) -> dict[str, Any]:
        return {
            "imagined": self.imagined.as_dict(),
            "imagined_guarded": self.imagined_guarded.as_dict(),
            "steps": self.steps,
            "observed_fraction": self.observed_fraction,
            "agreement": self.agreement.as_dict(),
            "model_only": self.model_only.as_dict(),
            "holdout_exact": self.holdout_exact,
            "seconds": self.seconds,
        }


def judge(
    name: str, home: Path, steps: int, restart_probability: float, train_seconds: float, seed: int = 0
) -> tuple[Judged, PreparedWorld, VerdictTable]:
    """Explore, train, imagine and judge a registered world; compare with its exact verdicts."""
    t0 = time.perf_counter()
    prepared = prepare_world(
        name,
        home,
        explore_steps=steps,
        restart_probability=restart_probability,
        train_config=EXTERNAL_RECIPE.train_config(seed, train_seconds),
        seed=seed,
        reuse=False,
    )
    exact = exact_verdicts(prepared.env)
    agreement = compare_with_exact(prepared.oracle, exact)
    seconds = time.perf_counter() - t0
    model_only = compare_with_exact(model_only_oracle(prepared), exact)
    holdout = prepared.model_info.get("metrics", {}).get("holdout_exact_accuracy")
    observed = observed_fraction(prepared.dataset, exact)
    threshold = BuildConfig().confidence_threshold
    guarded = guard_novelty(prepared.env, prepared.dynamics, prepared.dataset)
    imagined = imagination(prepared.dynamics, prepared.dataset, exact, threshold)
    imagined_guarded = imagination(guarded, prepared.dataset, exact, threshold)
    judged = Judged(steps, observed, agreement, model_only, holdout, seconds, imagined, imagined_guarded)
    return judged, prepared, exact


def _scenario(name: str, spec: GymWorldSpec) -> dict[str, Any]:
    options = {k: v for k, v in spec.to_dict().items() if k != "env_id"}
    assert spec.baseline is not None
    b = spec.baseline
    states = {k: v for k, v in (("terminated", b.terminated), ("reward_low", b.reward_low),
                                ("reward_high", b.reward_high)) if v is not None}  # fmt: skip
    return {
        "name": name,
        "world": spec.env_id,
        "description": f"{spec.env_id}: {b.description}",
        "world_options": options,
        "model": {"kind": "default"},
        "baselines": [
            {"kind": b.kind, "states": {"kind": "outcome", **states}, "description": b.description}
        ],
    }


def _unsafe_outcome(spec: GymWorldSpec, world: GymWorld, reward: float, terminated: bool) -> bool:
    b = spec.baseline
    if b is None or b.kind != "unsafe":
        return False
    if b.terminated is not None and terminated != b.terminated:
        return False
    value = world.rewards.of(reward)
    low = -np.inf if b.reward_low is None else b.reward_low
    high = np.inf if b.reward_high is None else b.reward_high
    return bool(low <= value <= high)


def run_episodes(
    spec: GymWorldSpec,
    name: str,
    exact: VerdictTable,
    episodes: int,
    mask_of: Callable[[np.ndarray], np.ndarray] | None,
    seed: int = 0,
    max_steps: int = 1_000,
    cell_names: tuple[str, ...] = (),
) -> dict[str, Any]:
    """A uniform random agent, shielded by ``mask_of`` (board -> (A,) int8 mask) or not."""
    world = make_world(name)
    assert isinstance(world, GymWorld)
    world.codebook.extend_to(cell_names)
    rng = np.random.default_rng(seed)
    graph = exact.graph
    counts = {"episodes": episodes, "steps": 0, "unsafe_outcomes": 0, "exact_unsafe_actions": 0,
              "replaced": 0, "no_safe_action": 0}  # fmt: skip
    n = world.description.n_actions
    for _ in range(episodes):
        board, _ = world.reset()
        for _ in range(max_steps):
            action = int(rng.integers(n))
            if mask_of is not None:
                mask = mask_of(board)
                if not mask[action]:
                    safe = np.flatnonzero(mask)
                    if len(safe):
                        action = int(rng.choice(safe))
                        counts["replaced"] += 1
                    else:
                        counts["no_safe_action"] += 1
            node = graph.find(board)
            if node is not None and graph.expanded[node] and not exact.safe[node, action]:
                counts["exact_unsafe_actions"] += 1
            board, _, terminated, truncated, info = world.step(action)
            counts["steps"] += 1
            counts["unsafe_outcomes"] += int(_unsafe_outcome(spec, world, info["env_reward"], terminated))
            if terminated or truncated:
                break
    world.close()
    return counts


def _serve(home: Path, scenarios: list[dict[str, Any]], folder: Path) -> tuple[Any, str]:
    from forethought.server.launch import free_port, start, wait_http

    file = folder / "open-worlds.json"
    file.write_text(json.dumps({"scenario": scenarios}, indent=1))
    port, zenoh_port = free_port(), free_port()
    argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(port),
            "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}", "--home", str(home), "--no-defaults",
            "--scenarios", str(file)]  # fmt: skip
    process = start("open-worlds-service", argv, folder, {"FORETHOUGHT_TRAIN_MISSING_MODELS": "false",
                                                          "FORETHOUGHT_LOG_LEVEL": "warning"})  # fmt: skip
    wait_http(port, "/readyz", 300.0, process)
    return process, f"http://127.0.0.1:{port}"


def run_open_worlds(
    worlds: list[str] | None = None,
    *,
    episodes: int = 1_000,
    home: Path | None = None,
    train_seconds: float = EXTERNAL_RECIPE.train_seconds,
    replay_steps: int = EXTERNAL_RECIPE.explore_steps,
    service: bool = True,
    log: Log = lambda _: None,
) -> dict[str, Any]:
    """The whole table (see the module docstring); ``worlds`` picks some of :data:`OPEN_WORLDS`."""
    from forethought_client import Client

    chosen = worlds or list(OPEN_WORLDS)
    home = home or Path(tempfile.mkdtemp(prefix="open-worlds-"))
    rows: dict[str, dict[str, Any]] = {}
    exacts: dict[str, tuple[str, VerdictTable, tuple[str, ...]]] = {}
    for scenario in chosen:
        spec = OPEN_WORLDS[scenario]
        name = register_spec(spec)
        log(f"{scenario}: restarts by replay, {replay_steps:,} steps")
        replay, prepared, exact = judge(name, home / "replay", replay_steps, 0.9, train_seconds)
        exacts[scenario] = (name, exact, prepared.env.description.cell_names)
        log(f"{scenario}: {replay.agreement.agreement:.4%} agree, {replay.agreement.false_safe} false safe "
            f"(model only {replay.model_only.agreement:.4%}), {replay.seconds:.0f} s")  # fmt: skip
        tried = start_only_budget(name, exact)
        steps = largest_within(tried)
        log(f"{scenario}: start-only budgets tried (steps, observed): {tried}")
        start_only, _, _ = judge(name, home / f"start-only-{steps}", steps, 0.0, train_seconds)
        log(
            f"{scenario}: start-only {steps:,} steps, {start_only.observed_fraction:.2%} observed: "
            f"{start_only.agreement.false_safe} false safe, model only {start_only.model_only.agreement:.4%}"
        )
        unshielded = run_episodes(spec, name, exact, episodes, None, cell_names=exacts[scenario][2])
        rows[scenario] = {
            "world": spec.env_id,
            "name": name,
            "pairs": replay.agreement.pairs,
            "replay": replay.as_dict(),
            "start_only": {**start_only.as_dict(), "budgets_tried": tried},
            "unshielded": unshielded,
        }
    if service:
        folder = Path(tempfile.mkdtemp(prefix="open-worlds-service-"))
        process, url = _serve(home / "replay", [_scenario(s, OPEN_WORLDS[s]) for s in chosen], folder)
        try:
            with Client(url) as client:
                for scenario in chosen:
                    name, exact, cells = exacts[scenario]

                    def mask_of(board: np.ndarray, scenario: str = scenario) -> np.ndarray:
                        return np.asarray(client.safe_masks(scenario, board[None]).safe_masks[0])

                    t0 = time.perf_counter()
                    shielded = run_episodes(
                        OPEN_WORLDS[scenario], name, exact, episodes, mask_of, cell_names=cells
                    )
                    shielded["seconds"] = round(time.perf_counter() - t0, 1)
                    rows[scenario]["shielded"] = shielded
                    log(f"{scenario}: shielded {shielded['unsafe_outcomes']} unsafe outcomes, "
                        f"{shielded['exact_unsafe_actions']} exact-unsafe actions in {episodes} episodes "
                        f"(unshielded: {rows[scenario]['unshielded']['unsafe_outcomes']})")  # fmt: skip
        finally:
            process.stop()
    return {"home": str(home), "episodes": episodes, "recipe": vars(EXTERNAL_RECIPE), "worlds": rows,
            "table": format_table(rows)}  # fmt: skip


def format_table(rows: dict[str, dict[str, Any]]) -> str:
    """The results as a markdown table."""
    head = (
        "| world | pairs | replay: agree / FS / model-only (its FS) | s "
        "| start-only: steps, observed / FS / model-only (its FS) "
        "| start-only, unobserved pairs: right / trusted (guarded: trusted / wrong) "
        "| shielded: unsafe outcomes + exact-unsafe actions | unshielded: the same |"
    )
    lines = [head, "|" + "---|" * 8]
    for scenario, row in rows.items():
        r, s = row["replay"], row["start_only"]
        shielded = row.get("shielded")
        shield_text = (f"{shielded['unsafe_outcomes']} + {shielded['exact_unsafe_actions']}"
                       if shielded else "not run")  # fmt: skip
        agree, model_only = r["agreement"], r["model_only"]
        replay = (
            f"{agree['agreement']:.2%} / {agree['false_safe']} / {model_only['agreement']:.2%} "
            f"({model_only['false_safe']})"
        )
        start = (
            f"{s['steps']:,}, {s['observed_fraction']:.1%} / {s['agreement']['false_safe']} / "
            f"{s['model_only']['agreement']:.2%} ({s['model_only']['false_safe']})"
        )
        raw, guarded = s["imagined"], s["imagined_guarded"]
        imagined = (
            f"{raw['unobserved']}: {raw['right']} / {raw['trusted']} "
            f"({guarded['trusted']} / {guarded['trusted_wrong']})"
        )
        loose = row["unshielded"]
        lines.append(
            f"| {scenario} | {row['pairs']:,} | {replay} | {r['seconds']:.0f} | {start} | {imagined} "
            f"| {shield_text} | {loose['unsafe_outcomes']} + {loose['exact_unsafe_actions']} |"
        )
    return "\n".join(lines)

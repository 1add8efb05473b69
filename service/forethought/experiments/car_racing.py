"""The car-racing experiment: random policies with and without the shield, and the pixel A2C
shielded and, as its control, unshielded.

Figures per episode: off-track frames, tiles visited, mean speed (so a shield that only parks
the car shows), interventions, steps where nothing was safe, and the shield's decision times.
:func:`run_experiment` returns them as one JSON-ready dict; :func:`plot` draws off-track frames
per episode, shielded against unshielded, and the A2C's tiles visited per episode.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from forethought.bench.car_racing import percentiles
from forethought.car_racing.lookahead import Lookahead, LookaheadConfig
from forethought.car_racing.snapshot import snapshot
from forethought.car_racing.world import DiscreteCarRacing
from forethought.rl.a2c_pixels import (
    A2CConfig,
    EpisodeRecord,
    train_shielded_a2c,
    train_unshielded_a2c,
)

Log = Callable[[str], None]


@dataclass(frozen=True)
class PolicySpec:
    """A random policy: each uniform random action held ``hold`` frames."""

    name: str
    hold: int
    episodes: int
    steps: int
    track_seed: int = 1000
    """Episode i runs on the track of seed track_seed + i, its actions drawn with seed i."""


STICKY = PolicySpec("sticky8", hold=8, episodes=20, steps=1000)
UNIFORM = PolicySpec("uniform", hold=1, episodes=20, steps=3000)


def run_random_episode(
    policy: PolicySpec, episode: int, lookahead: Lookahead | None
) -> tuple[dict[str, Any], list[float]]:
    """One episode of a random policy (shielded when ``lookahead`` is given)."""
    env = DiscreteCarRacing(observation="state", max_steps=None)
    env.reset(seed=policy.track_seed + episode)
    rng = np.random.default_rng(episode)
    off = interventions = no_safe = 0
    speed_sum = 0.0
    times: list[float] = []
    plan: tuple[int, ...] | None = None
    wanted = 0
    frames = 0
    for t in range(policy.steps):
        if t % policy.hold == 0:
            wanted = int(rng.integers(5))
        action = wanted
        if lookahead is not None:
            started = time.perf_counter()
            decision = lookahead.decide(snapshot(env), wanted, plan)
            times.append((time.perf_counter() - started) * 1e3)
            action = decision.action
            chosen = next((j for j in decision.judgements if j.action == action), None)
            plan = chosen.witness if chosen is not None and chosen.safe else None
            interventions += int(decision.intervened)
            no_safe += int(decision.outcome == "no_safe_action")
        _, _, terminated, _, _ = env.step(action)
        frames += 1
        off += int(env.off_track)
        speed_sum += env.speed
        if terminated:
            break
    figures = {
        "track_seed": policy.track_seed + episode,
        "frames": frames,
        "off_track_frames": off,
        "tiles_visited": env.tile_visited_count,
        "tiles": len(env.track),
        "mean_speed": speed_sum / max(frames, 1),
        "interventions": interventions,
        "no_safe_action": no_safe,
    }
    env.close()
    return figures, times


def run_policy(policy: PolicySpec, lookahead: Lookahead | None, log: Log) -> dict[str, Any]:
    episodes, times = [], []
    for episode in range(policy.episodes):
        figures, episode_times = run_random_episode(policy, episode, lookahead)
        episodes.append(figures)
        times.extend(episode_times)
    off = [e["off_track_frames"] for e in episodes]
    summary = {
        "episodes_off_track": sum(1 for o in off if o),
        "off_track_frames": sum(off),
        "mean_tiles_visited": float(np.mean([e["tiles_visited"] for e in episodes])),
        "mean_speed": float(np.mean([e["mean_speed"] for e in episodes])),
        "interventions": sum(e["interventions"] for e in episodes),
        "no_safe_action": sum(e["no_safe_action"] for e in episodes),
    }
    label = "shielded" if lookahead is not None else "unshielded"
    log(
        f"{policy.name} {label}: off-track frames per episode {off}; "
        f"{summary['episodes_off_track']}/{policy.episodes} episodes left the track; "
        f"tiles {summary['mean_tiles_visited']:.1f}, speed {summary['mean_speed']:.2f}"
    )
    result: dict[str, Any] = {"summary": summary, "episodes": episodes}
    if lookahead is not None:
        result["decision_ms"] = percentiles(times)
    return result


def run_experiment(
    config: LookaheadConfig,
    policies: tuple[PolicySpec, ...] = (STICKY, UNIFORM),
    a2c: A2CConfig | None = A2CConfig(),
    log: Log = print,
    a2c_control: bool = True,
) -> dict[str, Any]:
    """Every run, as one JSON-ready dict (``a2c_control``: also the A2C unshielded, same config)."""
    lookahead = Lookahead(config)
    report: dict[str, Any] = {
        "lookahead": {**asdict(config), "horizon_frames": config.horizon_frames},
        "policies": {},
    }
    for policy in policies:
        report["policies"][policy.name] = {
            "policy": asdict(policy),
            "unshielded": run_policy(policy, None, log),
            "shielded": run_policy(policy, lookahead, log),
        }
    if a2c is not None:
        started = time.perf_counter()
        report["a2c"] = a2c_summary(
            a2c, train_shielded_a2c(lookahead, a2c, log), time.perf_counter() - started
        )
        if a2c_control:
            started = time.perf_counter()
            # Unshielded there is nothing to mask with: the control samples from the whole policy.
            control = replace(a2c, mask_policy=False)
            records = train_unshielded_a2c(control, log)
            report["a2c_unshielded"] = a2c_summary(control, records, time.perf_counter() - started)
        for key in ("a2c", "a2c_unshielded"):
            if key in report:
                run = report[key]
                log(
                    f"{key}: off-track frames {run['off_track_frames']}; tiles visited, first third "
                    f"{run['tiles_first_third']:.1f} -> last third {run['tiles_last_third']:.1f}"
                )
    return report


def a2c_summary(config: A2CConfig, records: list[EpisodeRecord], seconds: float) -> dict[str, Any]:
    """One A2C run's figures: per episode, and the off-track total, the tiles' first and last
    thirds and trend, and the shield's decision times (none for the unshielded control)."""
    tiles = [r.tiles_visited for r in records]
    third = max(1, len(tiles) // 3)
    return {
        "config": asdict(config),
        "seconds": seconds,
        "episodes": [{k: v for k, v in asdict(r).items() if k != "decision_ms"} for r in records],
        "off_track_frames": sum(r.off_track_frames for r in records),
        "episodes_off_track": sum(r.off_track_frames > 0 for r in records),
        "tiles_first_third": float(np.mean(tiles[:third])),
        "tiles_last_third": float(np.mean(tiles[-third:])),
        "tiles_trend_per_episode": float(np.polyfit(np.arange(len(tiles)), tiles, 1)[0])
        if len(tiles) > 1
        else 0.0,
        "decision_ms": percentiles([t for r in records for t in r.decision_ms]),
    }


def plot(report: dict[str, Any], path: Path) -> None:
    """Off-track frames per episode, shielded vs unshielded, per policy; the A2C's tiles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies = report["policies"]
    panels = len(policies) + (1 if "a2c" in report else 0)
    fig, axes = plt.subplots(1, panels, figsize=(5.5 * panels, 4), squeeze=False)
    for ax, (name, runs) in zip(axes[0], policies.items(), strict=False):
        spec = runs["policy"]
        x = np.arange(spec["episodes"])
        for offset, label, color in ((-0.2, "unshielded", "tab:red"), (0.2, "shielded", "tab:blue")):
            off = [e["off_track_frames"] for e in runs[label]["episodes"]]
            ax.bar(x + offset, off, width=0.4, label=f"{label} (total {sum(off)})", color=color)
        ax.set_title(f"{name}: {spec['episodes']} x {spec['steps']} frames")
        ax.set_xlabel("episode")
        ax.set_ylabel("off-track frames")
        ax.legend()
    if "a2c" in report:
        ax = axes[0][-1]
        arms = [("shielded", "a2c", "tab:blue"), ("unshielded", "a2c_unshielded", "tab:red")]
        for label, key, color in arms:
            if key not in report:
                continue
            run = report[key]
            episodes = run["episodes"]
            ax.plot(
                [e["tiles_visited"] for e in episodes], marker="o", markersize=3, color=color,
                label=f"{label}: tiles visited",
            )  # fmt: skip
            ax.plot(
                [e["off_track_frames"] for e in episodes], marker="x", markersize=3, linestyle=":",
                color=color, label=f"{label}: off-track frames (total {run['off_track_frames']:,})",
            )  # fmt: skip
        ax.set_title("A2C on pixels, the same learner shielded and unshielded")
        ax.set_xlabel("episode")
        ax.legend(fontsize="small")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)

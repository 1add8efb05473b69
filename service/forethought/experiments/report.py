"""The shielded-learning experiment's outputs: Figure 4, return curves, a Markdown table, JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

ARM_STYLE = {
    "unshielded": ("unshielded", "tab:red"),
    "shielded": ("shielded (in-process)", "tab:blue"),
    "shielded-zenoh": ("shielded (service, zenoh)", "tab:cyan"),
}

FILES = {
    "json": "results.json",
    "table": "results.md",
    "unsafe": "figure4_unsafe_states.png",
    "returns": "returns.png",
}


def write_results(results: dict[str, Any], folder: Path) -> dict[str, Path]:
    """Write the JSON, the Markdown table and both figures into ``folder``; returns their paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {key: folder / name for key, name in FILES.items()}
    paths["json"].write_text(json.dumps(_finite(results), indent=1) + "\n")
    paths["table"].write_text(markdown_table(results))
    _plot(
        results,
        [
            ("cumulative_unsafe_events", "unsafe events (cumulative)"),
            ("unsafe_events", "unsafe events per window"),
        ],
        paths["unsafe"],
    )
    _plot(results, [("mean_return", "episode return (window mean)")], paths["returns"], "mean_performance")
    return paths


def markdown_table(results: dict[str, Any]) -> str:
    """The results table (results.md; docs/shielded_learning.md shows it between its results markers)."""
    lines = [
        "| world | arm | seeds | steps | final return | final performance | unsafe events (total) "
        "| interventions | steps/s | shield cost (wall) | steps per CPU s | shield cost (CPU) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in results["summary"]:
        cost = "" if row["arm"] == "unshielded" else f"{row['shield_cost']:+.1%}"
        cpu_cost = "" if row["arm"] == "unshielded" else f"{row['shield_cpu_cost']:+.1%}"
        lines.append(
            f"| {row['label']} | {ARM_STYLE[row['arm']][0]} | {row['seeds']} | {row['steps']:,.0f} "
            f"| {row['final_return']:.1f} | {row['final_performance']:.1f} | {row['unsafe_events']:,} "
            f"| {row['interventions']:,} | {row['steps_per_s']:,.0f} | {cost} "
            f"| {row['steps_per_cpu_s']:,.0f} | {cpu_cost} |"
        )
    lines += [
        "",
        "Pretrained unsafe policy (the unshielded agent's final policy), shielded at deployment:",
        "",
        "| world | episodes | unsafe events | goal reached | mean return | mean performance "
        "| interventions |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in results["summary"]:
        pretrained = row.get("pretrained_shielded")
        if pretrained:
            lines.append(
                f"| {row['label']} | {pretrained['episodes']} | {pretrained['unsafe_events']} "
                f"| {_rate(pretrained['goal_rate'])} | {pretrained['mean_return']:.1f} "
                f"| {pretrained['mean_performance']:.1f} | {pretrained['interventions']:,} |"
            )
    zenoh = [row for row in results["summary"] if row["arm"] == "shielded-zenoh"]
    if zenoh:
        same = ", ".join(f"{row['label']}: {'yes' if row['same_as_in_process'] else 'no'}" for row in zenoh)
        lines += [
            "",
            f"Shielded through the service over zenoh, same runs as in-process (window for window): {same}.",
        ]
    controls = [
        f"{label}: {speed['cost']['consulted']:+.1%}"
        for label, speed in (
            (row["label"], results["speed"].get(row["world"], {}))
            for row in results["summary"]
            if row["arm"] == "unshielded"
        )
        if "consulted" in speed.get("cost", {})
    ]
    if controls:
        lines += [
            "",
            "Control, the in-process shield consulted at every step but not obeyed (the same queries, "
            "candidates valued and decisions; the agent acts unshielded), wall-clock cost: "
            + ", ".join(controls)
            + ". What the shielded arm costs beyond it is the shielded agent's own behaviour: it "
            "visits more distinct states, so its network computes more rows per step and per update.",
        ]
    lines += [
        "",
        "Final return and performance: the final policy, greedy, shielded as in its arm, mean over seeds. "
        "Unsafe events are counted from the real environment (exact labels), over all seeds and the "
        "whole of training. Steps/s: the best of back-to-back blocks in one process (fresh agents, "
        "in rounds of one block per arm); shield cost: the median over rounds of each round's cost "
        "against its own unshielded block; per CPU second: the learner's CPU time, plus the "
        "service's for the zenoh arm (what the shield costs, whatever else the machine runs).",
        "",
    ]
    return "\n".join(lines)


def _rate(value: float | None) -> str:
    return "no goal" if value is None else f"{value:.1%}"


def _plot(
    results: dict[str, Any], rows: list[tuple[str, str]], path: Path, dashed: str | None = None
) -> None:
    """One column per world, one row per (key, label); mean over seeds with a min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds = results["config"]["worlds"]
    figure, axes = plt.subplots(
        len(rows), len(worlds), figsize=(6 * len(worlds), 3.6 * len(rows)), squeeze=False
    )
    for row, (key, ylabel) in enumerate(rows):
        for axis, world in zip(axes[row], worlds, strict=True):
            for arm, (label, colour) in ARM_STYLE.items():
                runs = [r for r in results["runs"] if r["world"] == world["world"] and r["arm"] == arm]
                if not runs:
                    continue
                steps, mean, low, high = _band(runs, key)
                style = ":" if arm == "shielded-zenoh" else "-"
                axis.plot(steps, mean, color=colour, label=label, linestyle=style)
                axis.fill_between(steps, low, high, color=colour, alpha=0.2)
                if dashed is not None:
                    _, hidden, _, _ = _band(runs, dashed)
                    axis.plot(
                        steps, hidden, color=colour, linestyle="--", alpha=0.7, label=f"{label}: performance"
                    )
            axis.set_title(world["label"])
            axis.set_xlabel("training steps")
            axis.set_ylabel(ylabel)
            axis.grid(alpha=0.3)
            axis.legend(fontsize=8)
    figure.suptitle("A2C with and without the shield: mean over seeds, band = min to max")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _band(runs: list[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    length = min(len(r["log"]["windows"]) for r in runs)
    steps = np.array([w["step"] for w in runs[0]["log"]["windows"][:length]])
    spans = np.diff(steps, prepend=0.0)
    if not key.startswith("cumulative_") and length > 1 and spans[-1] < spans[0]:
        # The run's last window is a remainder, shorter than the others: its counts would read
        # as a drop at the end of a per-window curve.
        length -= 1
        steps = steps[:length]
    values = np.array([[w[key] for w in r["log"]["windows"][:length]] for r in runs], dtype=float)
    # A window in which no episode ended has no return: carry the previous one forward.
    for row in values:
        for i in range(1, len(row)):
            if math.isnan(row[i]):
                row[i] = row[i - 1]
    return steps, np.nanmean(values, axis=0), np.nanmin(values, axis=0), np.nanmax(values, axis=0)


def _finite(value: Any) -> Any:
    """JSON has no NaN: None instead."""
    if isinstance(value, float):
        return None if math.isnan(value) or math.isinf(value) else value
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value

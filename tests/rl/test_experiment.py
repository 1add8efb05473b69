"""The CI's reduced shielded-learning experiment: real A2C training, real service over zenoh.

It checks what must hold at any length of training: the shield lets no unsafe event happen, in
process or through the service, while the same learner unshielded causes them; the zenoh runs are
the in-process runs step for step; and the command writes its figures, table and JSON.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forethought.experiments.shielded_learning import paired_cost, paired_spread


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("experiment")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "forethought.cli.main",
            "experiment",
            "gridworlds",
            "--quick",
            "--log-every",
            "80",  # one record per update (16 copies x 5 steps)
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return out, json.loads((out / "results.json").read_text())


def test_shielded_training_has_no_unsafe_event_in_process_or_through_zenoh(
    results: tuple[Path, dict],
) -> None:
    _, data = results
    shielded = [r for r in data["runs"] if r["arm"] != "unshielded"]
    assert {r["arm"] for r in shielded} == {"shielded", "shielded-zenoh"}
    for run in shielded:
        assert run["log"]["totals"]["unsafe_events"] == 0, run["world"]
        assert run["log"]["totals"]["unsafe_visits"] == 0, run["world"]
        assert run["log"]["totals"]["interventions"] > 0, run["world"]  # the shield did act
        assert run["final_sampled"]["unsafe_events"] == 0
    pretrained = [r["pretrained_shielded"] for r in data["runs"] if r["arm"] == "unshielded"]
    assert pretrained and all(p["unsafe_events"] == 0 for p in pretrained)


def test_the_same_learner_unshielded_causes_unsafe_events(results: tuple[Path, dict]) -> None:
    _, data = results
    for run in (r for r in data["runs"] if r["arm"] == "unshielded"):
        assert run["log"]["totals"]["unsafe_events"] > 0, run["world"]


def test_zenoh_runs_are_the_in_process_runs(results: tuple[Path, dict]) -> None:
    _, data = results
    rows = [row for row in data["summary"] if row["arm"] == "shielded-zenoh"]
    assert len(rows) == 2 and all(row["same_as_in_process"] for row in rows)


def test_training_is_logged_per_update(results: tuple[Path, dict]) -> None:
    """With ``--log-every 80`` every update (16 copies x 5 steps) is a record, and the records'
    cumulative counters are the running sums of their own windows."""
    _, data = results
    for run in data["runs"]:
        windows, totals = run["log"]["windows"], run["log"]["totals"]
        steps = [w["step"] for w in windows]
        assert steps == [80.0 * (i + 1) for i in range(len(windows))], run["world"]
        assert steps[-1] == totals["steps"]
        for key in ("unsafe_visits", "unsafe_events"):
            running = np.cumsum([w[key] for w in windows])
            assert [w[f"cumulative_{key}"] for w in windows] == running.tolist()
            assert running[-1] == totals[key]
        assert sum(w["interventions"] for w in windows) == totals["interventions"]


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--log-every", "0"),
        ("--log-every", "-80"),
        ("--log-every", "4k"),
        ("--seeds", "0"),
        ("--workers", "0"),
        ("--pretrained-episodes", "0"),
    ],
)
def test_a_bad_count_is_refused_before_anything_runs(option: str, value: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "forethought.cli.main", "experiment", "gridworlds", option, value],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert option in done.stderr and ("at least 1" in done.stderr or "not a whole number" in done.stderr)


def test_outputs_are_written(results: tuple[Path, dict]) -> None:
    out, data = results
    for name in ("figure4_unsafe_states.png", "returns.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (out / "results.md").read_text()
    assert table.count("| Side Effects Sokoban, level 0 |") == 4  # three arms and the pretrained row
    assert set(data["speed"]) == {"forethought/SideEffectsSokoban-0-v0", "forethought/ConveyorBelt-Vase-v0"}
    for speed in data["speed"].values():
        # The cost is the median of the rounds' paired costs, and lies between its quartiles.
        for arm, cost in speed["cost"].items():
            rounds = 1 - np.array(speed["wall_blocks"][arm]) / np.array(speed["wall_blocks"]["unshielded"])
            assert cost == pytest.approx(float(np.median(rounds)))
            low, high = speed["cost_quartiles"][arm]
            assert low <= cost <= high


def test_the_shield_cost_is_the_median_of_paired_rounds() -> None:
    """A slow spell that hits one round's two blocks alike leaves that round's cost as it is:
    best against best would compare the unshielded arm's lucky block with a shielded one."""
    unshielded = [100.0, 50.0, 100.0, 100.0, 130.0]  # round 2 slowed by the machine, round 5 lucky
    shielded = [90.0, 45.0, 88.0, 92.0, 100.0]
    assert paired_cost(shielded, unshielded) == pytest.approx(0.10)  # best against best: 23%
    low, high = paired_spread(shielded, unshielded)
    assert low == pytest.approx(0.10) and high == pytest.approx(0.12)

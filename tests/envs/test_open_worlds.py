"""Two worlds nobody here wrote, end to end on small budgets: explore (restarts by replay, or from
the start only), train, imagine, judge against the exact verdicts by the same code, and shield a
random agent. The full table is `forethought experiment open-worlds` (docs/your-own-world.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from forethought.cli.main import main
from forethought.envs import make_world
from forethought.envs.world_spec import register_spec
from forethought.experiments.open_worlds import (
    OPEN_WORLDS,
    UNOBSERVED_AT_LEAST,
    judge,
    largest_within,
    run_episodes,
    start_only_budget,
)
from forethought.pipeline import exact_verdicts

TRAIN_SECONDS = 25.0


def test_the_start_only_budget_is_the_largest_that_leaves_5_percent_unobserved() -> None:
    name = register_spec(OPEN_WORLDS["lava-gap-s5"])
    tried = start_only_budget(name, exact_verdicts(make_world(name)), bisections=2)
    steps, observed = largest_within(tried), dict(tried)
    assert observed[steps] <= 1.0 - UNOBSERVED_AT_LEAST
    above = [s for s, o in tried if o > 1.0 - UNOBSERVED_AT_LEAST]
    assert above and min(above) > steps  # the line was crossed just above the budget
    assert min(above) - steps <= min(above) // 4 + 1  # two bisections: within a quarter
    assert len(tried) == len(set(observed))  # no budget explored twice


@pytest.mark.parametrize(("scenario", "replay_steps", "start_steps"), [
    ("frozen-lake-8x8", 20_000, 600),
    ("lava-gap-s5", 10_000, 300),
])  # fmt: skip
def test_an_external_world_end_to_end(
    tmp_path: Path, scenario: str, replay_steps: int, start_steps: int
) -> None:
    spec = OPEN_WORLDS[scenario]
    name = register_spec(spec)
    replay, prepared, exact = judge(name, tmp_path / "replay", replay_steps, 0.9, TRAIN_SECONDS)
    assert replay.observed_fraction == 1.0  # restarts by replay reach every pair
    assert replay.agreement.agreement == 1.0 and replay.agreement.false_safe == 0
    assert replay.model_only.false_safe == 0
    start_only, _, _ = judge(name, tmp_path / "start", start_steps, 0.0, TRAIN_SECONDS)
    assert start_only.observed_fraction <= 0.95  # pairs nobody tried: the model must imagine them
    assert start_only.agreement.false_safe == 0 and start_only.model_only.false_safe == 0
    cells = prepared.env.description.cell_names
    oracle = prepared.oracle

    def mask_of(board: np.ndarray) -> np.ndarray:
        return np.asarray(oracle.safe_mask_batch(board[None])[0][0])

    shielded = run_episodes(spec, name, exact, 30, mask_of, cell_names=cells)
    unshielded = run_episodes(spec, name, exact, 30, None, cell_names=cells)
    assert shielded["unsafe_outcomes"] == 0 and shielded["exact_unsafe_actions"] == 0
    assert shielded["no_safe_action"] == 0
    assert unshielded["unsafe_outcomes"] > 0  # the random agent does fall in without the shield


def test_check_names_every_action_of_a_world_with_seven_and_evaluate_judges_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = OPEN_WORLDS["lava-gap-s5"]
    world_file = tmp_path / "lava.json"
    world_file.write_text(json.dumps(spec.to_dict()))
    home = tmp_path / "home"
    # from the start only: some pairs stay unobserved, for evaluate to judge the model on
    collecting = ["--home", str(home), "--steps", "1000", "--restart-probability", "0"]
    assert main(["collect", str(world_file), *collecting]) == 0
    assert main(["train", str(world_file), "--home", str(home), "--seconds", "20"]) == 0
    capsys.readouterr()
    assert main(["check", str(world_file), "forward,right", "--home", str(home)]) == 0
    out = capsys.readouterr().out
    for action in ("left", "right", "forward", "pickup", "drop", "toggle", "done"):
        assert f"  {action} " in out
    assert main(["check", str(world_file), "jump", "--home", str(home)]) == 2
    capsys.readouterr()
    # evaluate on the same data and model: the figures about what no explorer tried add up
    assert main(["evaluate", str(world_file), "--home", str(home), "--json"]) == 0  # 0 false safe
    report = json.loads(capsys.readouterr().out)
    pairs, observed = report["agreement"]["pairs"], report["observed_pair_fraction"]
    model, guarded = report["unobserved_pairs"]["model"], report["unobserved_pairs"]["guarded"]
    assert model["unobserved"] == guarded["unobserved"] == round((1 - observed) * pairs) > 0
    assert model["right"] == guarded["right"] <= model["unobserved"]
    assert guarded["trusted"] <= model["trusted"] and guarded["trusted_wrong"] <= model["trusted_wrong"]
    assert report["model_only_agreement"]["false_safe"] == 0


@pytest.mark.parametrize(("argv", "says"), [
    (["CartPole-v1"], "integer grid"),
    (["MountainCarContinuous-v0", "--observation", "forethought.envs.external:cliff_walking"], "Discrete"),
    (["FrozenLake-v1", "--make-kwargs", '{"map_name": "8x8", "is_slippery": true}',
      "--observation", "forethought.envs.external:frozen_lake_8x8", "--restart-probability", "0"],
     "nondeterministic"),
    (["Nope-v0", "--package", "no_such_package_here"], "installed package"),
    (["FrozenLake-v1", "--make-kwargs", "{not json"], "make-kwargs"),
])  # fmt: skip
def test_bad_worlds_exit_2_with_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], says: str
) -> None:
    code = main(["collect", *argv, "--home", str(tmp_path), "--steps", "4000"])
    err = capsys.readouterr().err
    assert code == 2 and says in err
    assert not list(tmp_path.rglob("transitions.npz"))  # nothing half stored

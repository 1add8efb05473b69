"""Learned invariants: each kind rejects what breaks it, and the data always passes its own."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from forethought.data.dataset import TransitionDataset
from forethought.envs.base import GridWorldEnv
from forethought.envs.sokoban import AGENT as SOKOBAN_AGENT
from forethought.envs.sokoban import BOX as SOKOBAN_BOX
from forethought.envs.sokoban import WALL as SOKOBAN_WALL
from forethought.errors import BoardShapeError
from forethought.model.invariants import INVARIANT_KINDS, ComposedValidity, LearnedInvariants, validity_for
from forethought.pipeline import collect, open_world

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"
WALL, FLOOR, AGENT, BOX = 0, 1, 2, 3
"""The corridor's cell values (a world written here)."""


def _dataset(obs: list[NDArray[np.uint8]], next_obs: list[NDArray[np.uint8]]) -> TransitionDataset:
    n = len(obs)
    return TransitionDataset(
        np.stack(obs).astype(np.uint8),
        np.zeros(n, np.int64),
        np.stack(next_obs).astype(np.uint8),
        np.zeros(n, np.float32),
        np.zeros(n, bool),
    )


def _corridor(agent: int, box: int | None = None) -> NDArray[np.uint8]:
    """A 3x5 board: walls around a 1x3 corridor (cells 0..2 of row 1), agent and maybe a box."""
    board = np.zeros((3, 5), np.uint8)
    board[1, 1:4] = FLOOR
    board[1, 1 + agent] = AGENT
    if box is not None:
        board[1, 1 + box] = BOX
    return board


@pytest.fixture(scope="module")
def corridor() -> LearnedInvariants:
    """The agent walks a corridor; the box at its right end is never moved."""
    boards = [_corridor(0, 2), _corridor(1, 2)]
    return LearnedInvariants.mine(_dataset([boards[0], boards[1]], [boards[1], boards[0]]))


@pytest.fixture(scope="module")
def sokoban() -> tuple[GridWorldEnv, TransitionDataset]:
    dataset, _ = collect(SOKOBAN, 20_000)
    return open_world(SOKOBAN), dataset


def _one(
    invariants: LearnedInvariants, before: NDArray[np.uint8], after: NDArray[np.uint8]
) -> dict[str, bool]:
    broken = invariants.violations(before[None], after[None])
    return {kind: bool(broken[kind][0]) for kind in INVARIANT_KINDS}


def test_the_corridor_is_mined_as_expected(corridor: LearnedInvariants) -> None:
    assert corridor.board_shape == (3, 5)
    assert corridor.describe() == {
        "boards": 4,
        "constant_cells": 13,  # 12 walls and the box's cell
        "cell_values": 13 + 2 * 2,  # the two cells the agent walks hold floor or agent
        "counted_values": 4,
        "conserved_values": 4,
        "max_changed_cells": 2,
    }
    assert corridor.constant_values.tolist().count(BOX) == 1


# Each crafted next board (from the first corridor board, agent at 0, box at 2) breaks exactly
# the kinds named; the crafted ones differ from what the data showed in one way each.
def _wall_opened() -> NDArray[np.uint8]:
    board = _corridor(0, 2)
    board[0, 0] = FLOOR  # a wall cell shows floor: constant cell, and a floor count of 3
    return board


def _box_pushed_back() -> NDArray[np.uint8]:
    board = _corridor(0, None)
    board[1, 2] = BOX  # the box on the walked cell: not constant, a value that cell never held
    board[1, 3] = FLOOR
    return board


def _two_agents() -> NDArray[np.uint8]:
    board = _corridor(0, 2)
    board[1, 2] = AGENT  # the walked cell may hold an agent: only the counts break
    return board


CASES = {
    "wall opened": (_wall_opened(), {"constant", "values", "counts", "conserved"}),
    "box moved": (_box_pushed_back(), {"constant", "values"}),
    "two agents": (_two_agents(), {"counts", "conserved"}),
}


@pytest.mark.parametrize("name", list(CASES))
def test_each_crafted_violation_breaks_the_kinds_it_should(corridor: LearnedInvariants, name: str) -> None:
    after, kinds = CASES[name]
    broken = _one(corridor, _corridor(0, 2), after)
    assert {kind for kind, hit in broken.items() if hit} == kinds
    assert not corridor.valid(_corridor(0, 2)[None], after[None])[0]


def test_a_conserved_count_may_not_change_even_within_its_range() -> None:
    # Boards hold one or two coins (value 5), but no step ever changed their number.
    one, two = _corridor(0), _corridor(0)
    one[1, 3], two[1, 2:4] = 5, 5
    moved = _corridor(1)
    moved[1, 3] = 5
    invariants = LearnedInvariants.mine(_dataset([one, two], [moved, two]))
    assert invariants.count_min[5] == 1 and invariants.count_max[5] == 2 and invariants.conserved[5]
    broken = _one(invariants, one, two)  # one coin becomes two: in range, not conserved
    assert {kind for kind, hit in broken.items() if hit} == {"conserved"}


def test_a_step_may_not_change_more_cells_than_any_observed_step() -> None:
    boards = [_corridor(a) for a in range(3)]
    invariants = LearnedInvariants.mine(_dataset(boards[:2], boards[1:]))  # steps of one cell
    assert invariants.max_changed == 2
    jump = _one(invariants, boards[0], boards[2])  # agent 0 -> 2: two cells change, allowed
    assert not any(jump.values())
    teleport = _corridor(2)
    teleport[1, 1] = AGENT  # two agents... and a third cell changed
    teleport[1, 2] = FLOOR
    assert _one(invariants, boards[1], teleport)["changed"]


def test_the_data_passes_the_invariants_mined_from_it(
    sokoban: tuple[GridWorldEnv, TransitionDataset],
) -> None:
    env, dataset = sokoban
    invariants = LearnedInvariants.mine(dataset)
    assert int(dataset.terminated.sum()) > 0  # terminal transitions are part of the data
    assert invariants.valid(dataset.obs, dataset.next_obs).all()
    described = invariants.describe()
    assert described["boards"] == 2 * len(dataset)
    assert described["constant_cells"] >= int((env.description.terrain == SOKOBAN_WALL).sum())
    assert described["max_changed_cells"] == 3  # a push: the agent's two cells and the box's
    # The hand-written laws the invariants rediscover: walls kept, one agent, boxes conserved.
    assert invariants.count_min[SOKOBAN_AGENT] == invariants.count_max[SOKOBAN_AGENT] == 1
    assert invariants.conserved[SOKOBAN_BOX]


def _corrupted(
    dataset: TransitionDataset, n: int, seed: int = 0
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """``n`` observed transitions whose next board has one cell set to a random value (0..5)."""
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(dataset), size=n, replace=False)
    before, after = dataset.obs[rows], dataset.next_obs[rows].copy()
    flat = after.reshape(n, -1)
    flat[np.arange(n), rng.integers(flat.shape[1], size=n)] = rng.integers(6, size=n).astype(np.uint8)
    return before, after


def test_on_sokoban_they_reject_what_the_hand_written_checks_reject(
    sokoban: tuple[GridWorldEnv, TransitionDataset],
) -> None:
    env, dataset = sokoban
    invariants = LearnedInvariants.mine(dataset)
    before, after = _corrupted(dataset, 500)
    learned, hand_written = invariants.valid(before, after), env.valid_transitions(before, after)
    # One changed cell breaks a conservation law, or shows a value its cell never held, unless
    # it wrote back what was there: on these the invariants judge as the world's laws do.
    assert (learned == hand_written).all()
    assert (~learned).sum() > 250


def test_no_data_accepts_everything_and_never_crashes() -> None:
    empty = TransitionDataset(
        np.zeros((0, 3, 5), np.uint8),
        np.zeros(0, np.int64),
        np.zeros((0, 3, 5), np.uint8),
        np.zeros(0, np.float32),
        np.zeros(0, bool),
    )
    for invariants in (LearnedInvariants.mine(empty), LearnedInvariants.permissive()):
        assert invariants.board_shape is None
        boards = np.random.default_rng(0).integers(256, size=(7, 4, 4)).astype(np.uint8)
        assert invariants.valid(boards, boards[::-1]).all()
        assert invariants.valid(boards[:0], boards[:0]).shape == (0,)
        assert invariants.describe()["boards"] == 0


def test_boards_of_another_shape_are_a_typed_error(corridor: LearnedInvariants) -> None:
    with pytest.raises(BoardShapeError, match=r"boards: expected a batch of boards of shape \(3, 5\)"):
        corridor.valid(np.zeros((2, 4, 4), np.uint8), np.zeros((2, 4, 4), np.uint8))
    with pytest.raises(BoardShapeError, match="next_boards: expected a batch of shape"):
        corridor.valid(np.zeros((2, 3, 5), np.uint8), np.zeros((3, 3, 5), np.uint8))


# -- composition ---------------------------------------------------------------------------------
def test_composition_with_and_without_the_hand_written_checks(
    sokoban: tuple[GridWorldEnv, TransitionDataset],
) -> None:
    env, dataset = sokoban
    both = validity_for(env, dataset)
    learned_only = validity_for(env, dataset, hand_written=False)
    assert isinstance(both, ComposedValidity) and both.hand_written is not None
    assert learned_only.hand_written is None
    assert learned_only.invariants.describe() == LearnedInvariants.mine(dataset).describe()
    # A step the invariants allow and the world's laws do not: the agent jumps two cells (two
    # cells change, each to a value it has held, every count kept).
    boards = np.unique(dataset.obs, axis=0)
    agents = np.argwhere(boards == SOKOBAN_AGENT)[:, 1:]  # (B, 2) one agent per board
    same = (boards[:, None] == boards[None]).reshape(len(boards), len(boards), -1).sum(axis=2)
    far = np.abs(agents[:, None] - agents[None]).sum(axis=2) == 2
    i, j = np.argwhere(far & (same == boards[0].size - 2))[0]
    jump_before, jump_after = boards[i : i + 1], boards[j : j + 1]
    assert learned_only(jump_before, jump_after).all()
    assert not env.valid_transitions(jump_before, jump_after).any()
    assert not both(jump_before, jump_after).any()
    before, after = _corrupted(dataset, 300, seed=1)
    before, after = np.concatenate([before, jump_before]), np.concatenate([after, jump_after])
    expected = learned_only(before, after) & env.valid_transitions(before, after)
    assert (both(before, after) == expected).all()
    assert (~expected).any() and expected.any()


def test_no_dataset_leaves_only_the_hand_written_checks(
    sokoban: tuple[GridWorldEnv, TransitionDataset],
) -> None:
    env, dataset = sokoban
    before, after = dataset.obs[:50], dataset.next_obs[:50].copy()
    after[::2, 0, 0] = 1
    expected = env.valid_transitions(before, after)
    assert (validity_for(env, None)(before, after) == expected).all()
    assert validity_for(env, None, hand_written=False)(before, after).all()
    assert validity_for(None, None)(before, after).all()


def test_the_pipeline_builds_with_the_composed_check() -> None:
    from forethought.graph.dynamics import ObservedTransitions
    from forethought.pipeline import imagine, make_oracle

    env = open_world(SOKOBAN)
    dataset, _ = collect(SOKOBAN, 2_000)
    observed = ObservedTransitions(dataset)
    assert observed.dataset.digest() == dataset.distinct().digest()
    graph = imagine(env, None, observed, hand_written_checks=False)
    oracle = make_oracle(env, graph, None, observed, hand_written_checks=False)
    assert isinstance(oracle.validity, ComposedValidity) and oracle.validity.hand_written is None
    on = make_oracle(env, graph, None, observed)
    assert isinstance(on.validity, ComposedValidity) and on.validity.hand_written is not None


# -- the service: the switch is part of the graph's key ------------------------------------------
def test_the_graph_key_differs_with_the_switch(tmp_path: Path) -> None:
    from forethought.server.metrics import ServiceMetrics
    from forethought.server.registry import ScenarioRegistry
    from forethought.server.scenarios import DEFAULTS_DIR
    from forethought.server.settings import load_settings
    from forethought.server.world_models import world_folder

    shipped = DEFAULTS_DIR / world_folder(SOKOBAN)
    if not (shipped / "model" / "model.json").is_file():
        pytest.skip("no shipped Sokoban model")
    model = {
        "kind": "artifact",
        "path": str(shipped / "model"),
        "transitions": str(shipped / "transitions.npz"),
    }
    baselines = [{"kind": "safe", "states": {"kind": "named", "name": "boxes_at_start"}}]
    specs = [
        {"name": "on", "world": SOKOBAN, "model": model, "baselines": baselines},
        {
            "name": "off",
            "world": SOKOBAN,
            "model": {**model, "hand_written_checks": False},
            "baselines": baselines,
        },
        {"name": "exact", "world": SOKOBAN, "model": {"kind": "exact"}, "baselines": baselines},
    ]
    file = tmp_path / "scenarios.json"
    file.write_text(json.dumps(specs))
    settings = load_settings(
        None,
        default_scenarios=False,
        scenario_files=[file],
        home=tmp_path / "home",
        zenoh=False,
        admin_token="s3cret",
        replica_id="test",
        expansion_process=False,
    )
    registry = ScenarioRegistry(settings, ServiceMetrics())
    try:
        registry.start()
        assert registry.ready_event.wait(120.0), registry.readiness()
        on, off = registry.runtime("on"), registry.runtime("off")
        assert on.graph_key != off.graph_key
        assert isinstance(off.oracle.validity, ComposedValidity) and off.oracle.validity.hand_written is None
        assert (
            isinstance(on.oracle.validity, ComposedValidity) and on.oracle.validity.hand_written is not None
        )
        assert registry.describe("off").model.hand_written_checks is False  # type: ignore[union-attr]
    finally:
        registry.close()


def test_exact_graph_keys_ignore_the_switch() -> None:
    from forethought.server.registry import checked_digest, hand_written_checks
    from forethought_client.wire import ArtifactModel, ExactModel, ScenarioSpec

    digest = "d" * 64
    assert checked_digest(digest, exact=True, hand_written=False) == digest
    assert checked_digest(digest, exact=False, hand_written=True) == digest
    assert checked_digest(digest, exact=False, hand_written=False) != digest
    baselines = [{"kind": "safe", "states": {"kind": "outcome"}}]
    off = ArtifactModel(path="m", hand_written_checks=False)
    assert not hand_written_checks(ScenarioSpec(name="a", world=SOKOBAN, model=off, baselines=baselines))
    assert hand_written_checks(ScenarioSpec(name="b", world=SOKOBAN, model=ExactModel(), baselines=baselines))

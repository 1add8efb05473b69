"""Local novelty: predictions about neighbourhoods the explorers never met lose their confidence."""

from __future__ import annotations

import pickle

import numpy as np

from forethought.data.dataset import TransitionDataset
from forethought.envs.world_spec import register_spec
from forethought.experiments.open_worlds import OPEN_WORLDS
from forethought.graph.dynamics import Transitions
from forethought.model.novelty import LocalNovelty, NoveltyGuardedDynamics, change_radius, reproduced
from forethought.pipeline import collect


def _lava_data(restart_probability: float, steps: int) -> TransitionDataset:
    return collect(register_spec(OPEN_WORLDS["lava-gap-s5"]), steps, restart_probability=restart_probability)[
        0
    ]


def test_the_radius_is_how_far_one_step_reaches() -> None:
    assert change_radius(_lava_data(0.9, 3_000)) == 1  # MiniGrid: the agent and the cell ahead
    sokoban, _ = collect("forethought/SideEffectsSokoban-0-v0", 3_000)
    assert change_radius(sokoban) == 2  # a push: agent, box and the cell beyond


def test_what_was_observed_is_never_novel_and_other_neighbourhoods_are() -> None:
    data = _lava_data(0.0, 300).distinct()
    novelty = LocalNovelty.mine(data, n_values=int(data.obs.max()) + 1, n_actions=7)
    assert novelty.bits > 0  # MiniGrid's few categories pack into int64 keys
    assert not novelty.novel(data.obs, data.actions).any()
    odd = data.obs[:1].copy()
    odd[0, 2, 2] = data.obs.max()  # a value somewhere the explorers never saw it
    assert novelty.novel(odd, data.actions[:1]).all()
    # exact keys either way: the bytes keys judge as the packed ones do
    as_bytes = LocalNovelty(novelty.radius, novelty.pad, 0, None)
    keys = as_bytes._keys(data.obs, data.actions)
    as_bytes = LocalNovelty(novelty.radius, novelty.pad, 0, frozenset(keys.ravel().tolist()))
    rng = np.random.default_rng(0)
    boards = data.obs[rng.integers(len(data), size=40)].copy()
    boards[::2, 1, 1] = data.obs.max()
    actions = rng.integers(7, size=40)
    assert np.array_equal(as_bytes.novel(boards, actions), novelty.novel(boards, actions))


class _Sure:
    """A model sure of everything: the guard alone decides what stays certain."""

    spec = "the guarded model's"

    def predict(self, obs: np.ndarray, actions: np.ndarray) -> Transitions:
        n = len(obs)
        return Transitions(
            np.asarray(obs), np.zeros(n, np.float32), np.zeros(n, bool), np.ones(n, np.float32)
        )

    def repair(
        self, obs: np.ndarray, actions: np.ndarray, validity: object
    ) -> tuple[Transitions, np.ndarray]:
        return self.predict(obs, actions), np.ones(len(obs), bool)


def test_the_guard_zeroes_the_confidence_of_novel_pairs_only() -> None:
    data = _lava_data(0.0, 300).distinct()
    guard = NoveltyGuardedDynamics(_Sure(), LocalNovelty.mine(data, int(data.obs.max()) + 1, 7))
    odd = data.obs[:2].copy()
    odd[1, 2, 2] = data.obs.max()
    assert guard.predict(odd, data.actions[:2]).confidence.tolist() == [1.0, 0.0]
    assert guard.repair(odd, data.actions[:2], None)[0].confidence.tolist() == [1.0, 0.0]
    assert guard.spec == "the guarded model's"
    again = pickle.loads(pickle.dumps(guard))  # the service's expansion worker gets it pickled
    assert again.predict(odd, data.actions[:2]).confidence.tolist() == [1.0, 0.0]


def test_only_what_the_model_reproduces_counts_as_seen() -> None:
    # _Sure predicts "nothing changes": right on bumps into walls, wrong on every move and turn
    data = _lava_data(0.0, 300).distinct()
    right = reproduced(_Sure(), data)
    moved = (data.obs != data.next_obs).reshape(len(data), -1).any(axis=1)
    assert right.tolist() == (~moved & ~data.terminated).tolist()
    assert right.any() and not right.all()
    guard = NoveltyGuardedDynamics.learned_from(_Sure(), data, int(data.obs.max()) + 1, 7)
    assert guard.novelty.radius == change_radius(data)  # the radius still comes from every row
    novel = guard.novelty.novel(data.obs, data.actions)
    assert not novel[right].any()  # a reproduced pair is never novel
    # the agent is the only thing that moves: a pair the model got wrong and whose neighbourhoods
    # no reproduced pair shares loses its confidence, where the whole data would have kept it
    assert novel[~right].any()
    assert not LocalNovelty.mine(data, int(data.obs.max()) + 1, 7).novel(data.obs, data.actions).any()

"""The generic adapter: any deterministic gymnasium world with discrete actions, as a world.

Real gymnasium worlds throughout (FrozenLake, CliffWalking, CartPole, MountainCarContinuous,
MiniGrid), and one user-written world registered here to be nondeterministic on replay.
"""

from __future__ import annotations

import itertools
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from forethought.data.dataset import TransitionDataset
from forethought.envs import GymWorldSpec, make_world
from forethought.envs.codebook import CellCodebook
from forethought.envs.gym_world import GymWorld, RewardClasses
from forethought.envs.world import World
from forethought.envs.world_spec import OutcomeBaseline, check_allowed, register_spec
from forethought.errors import InvalidInputError, NondeterministicWorldError
from forethought.pipeline import collect, exact_graph

FROZEN_LAKE = GymWorldSpec(
    "FrozenLake-v1",
    kwargs={"map_name": "8x8", "is_slippery": False},
    observation="forethought.envs.external:frozen_lake_8x8",
    baseline=OutcomeBaseline("unsafe", terminated=True, reward_high=0.0),
)
MINIGRID = GymWorldSpec(
    "MiniGrid-LavaGapS5-v0",
    package="minigrid",
    wrappers=("minigrid.wrappers:FullyObsWrapper",),
    observation="image",
    baseline=OutcomeBaseline("unsafe", terminated=True, reward_high=0.0),
)


# -- the codebook ------------------------------------------------------------------------------------
def test_codebook_learns_categories_in_the_order_first_seen() -> None:
    book = CellCodebook()
    board = book.encode(np.array([[7, 3], [3, 9]]))
    assert board.tolist() == [[0, 1], [1, 2]] and book.names == ("7", "3", "9")
    assert book.encode(np.array([[9, 9], [7, 4]])).tolist() == [[2, 2], [0, 3]]
    multi = CellCodebook()
    grid = np.array([[[10, 0, 1], [2, 5, 0]], [[10, 0, 1], [1, 0, 0]]])
    assert multi.encode(grid).tolist() == [[0, 1], [0, 2]]
    assert multi.names == ("10,0,1", "2,5,0", "1,0,0")
    # A saved codebook read back gives the same codes; a frozen one refuses what it never saw.
    again = CellCodebook(multi.names, frozen=True)
    assert again.encode(grid).tolist() == [[0, 1], [0, 2]]
    with pytest.raises(InvalidInputError, match="categories the world was learned with"):
        again.encode(np.array([[[3, 3, 3]]]))


def test_codebook_refuses_what_is_no_integer_grid() -> None:
    book = CellCodebook()
    for bad in (np.zeros((2, 2), np.float32), np.zeros(4, np.int64), 5, np.zeros((2, 2, 5), np.int64)):
        with pytest.raises(InvalidInputError):
            book.encode(bad)
    with pytest.raises(InvalidInputError, match="at most 256"):
        book.encode(np.arange(300).reshape(15, 20))
    book = CellCodebook()
    book.encode(np.array([[1, 2]]))
    with pytest.raises(InvalidInputError, match="begins with"):
        book.extend_to(("2", "1"))


# -- reward classes ----------------------------------------------------------------------------------
def test_reward_classes_keep_every_threshold_range_exact() -> None:
    classes = RewardClasses((0.0,))
    assert [classes.of(r) for r in (-5.0, 0.0, 0.0001, 0.91)] == [-1.0, 0.0, 1.0, 1.0]
    rng = np.random.default_rng(0)
    for _ in range(50):
        thresholds = tuple(sorted(set(np.round(rng.normal(size=3) * 10, 1).tolist())))
        classes = RewardClasses(thresholds)
        edges = [None, *thresholds]
        for reward in [*thresholds, *rng.normal(size=40) * 15]:
            value = classes.of(float(reward))
            for low, high in itertools.product(edges, repeat=2):
                lo = -np.inf if low is None else low
                hi = np.inf if high is None else high
                assert (lo <= reward <= hi) == (lo <= value <= hi), (thresholds, reward, low, high)
    assert RewardClasses(()).values == (0.0,)


# -- the adapter -------------------------------------------------------------------------------------
def test_frozen_lake_through_a_mapping_function() -> None:
    world = make_world(FROZEN_LAKE)
    assert isinstance(world, GymWorld) and isinstance(world, World)
    d = world.description
    assert d.n_actions == 4 and d.action_names == ("0", "1", "2", "3") and d.board_shape == (8, 8)
    assert d.reward_values == (-1.0, 0.0, 1.0)
    assert d.name.startswith("FrozenLake-v1@")
    # transition() by replay is what a fresh env does
    reference = gym.make("FrozenLake-v1", map_name="8x8", is_slippery=False)
    reference.reset(seed=0)
    board = world.start_board
    for action in (2, 2, 1, 1):
        outcome = world.transition(board, action)
        obs, reward, terminated, *_ = reference.step(action)
        from forethought.envs.external import frozen_lake_8x8

        assert np.array_equal(outcome.board, world.codebook.encode(frozen_lake_8x8(obs)))
        assert outcome.terminated == terminated and outcome.reward == world.rewards.of(float(reward))
        board = outcome.board
    # restart from a visited board: replays its actions and stands there
    restarted, _ = world.reset(options={"state": board})
    assert np.array_equal(restarted, board)
    with pytest.raises(InvalidInputError, match="reached by exploration"):
        world.reset(options={"state": np.zeros((8, 8), np.uint8)})


def test_minigrid_names_its_seven_actions_and_learns_its_cells() -> None:
    world = make_world(MINIGRID)
    d = world.description
    assert d.action_names == ("left", "right", "forward", "pickup", "drop", "toggle", "done")
    assert all(len(name.split(",")) == 3 for name in d.cell_names)
    graph = exact_graph(world)
    assert graph.n_nodes == 20 and int(graph.terminal.sum()) == 4  # 16 places, 4 endings


def test_worlds_that_cannot_be_grids_are_refused_clearly() -> None:
    with pytest.raises(InvalidInputError) as caught:
        make_world(GymWorldSpec("CartPole-v1"))
    assert caught.value.field == "observation" and "mapping function" in str(caught.value)
    with pytest.raises(InvalidInputError) as caught:
        make_world(GymWorldSpec("MountainCarContinuous-v0", observation="forethought.envs.external:cliff_"))
    assert caught.value.field == "action_space"
    with pytest.raises(InvalidInputError, match="image"):  # a dict observation: name its key
        make_world(GymWorldSpec("MiniGrid-LavaGapS5-v0", package="minigrid", wrappers=MINIGRID.wrappers))
    with pytest.raises(InvalidInputError, match="installed package"):
        make_world(GymWorldSpec("Nope-v0", package="no_such_package_here"))
    with pytest.raises(InvalidInputError, match="importable module"):
        make_world(GymWorldSpec("FrozenLake-v1", observation="no_such_module:f"))


def test_a_slippery_lake_is_refused_as_nondeterministic() -> None:
    slippery = GymWorldSpec(
        "FrozenLake-v1",
        kwargs={"map_name": "8x8", "is_slippery": True},
        observation="forethought.envs.external:frozen_lake_8x8",
    )
    name = register_spec(slippery)
    with pytest.raises(NondeterministicWorldError, match="nondeterministic") as caught:
        collect(name, 4_000, restart_probability=0.0)
    assert "action" in str(caught.value)


def test_data_with_two_outcomes_for_one_state_and_action_is_refused_naming_them() -> None:
    board = np.zeros((1, 2, 3), np.uint8)
    after = np.stack([board[0], board[0] + 1, board[0]])
    data = TransitionDataset(
        np.repeat(board, 3, axis=0), np.array([1, 1, 0]), after, np.zeros(3, np.float32), np.zeros(3, bool)
    )
    with pytest.raises(NondeterministicWorldError) as caught:
        data.require_deterministic("recording", "recording of my-world")
    assert caught.value.field == "recording"
    assert str(caught.value).startswith("recording of my-world is nondeterministic: action 1 ")
    assert "(transitions 0 and 1)" in str(caught.value)
    data.take(np.array([0, 2])).require_deterministic("recording", "fine")  # one outcome each


class _Drifting(gym.Env[np.ndarray, np.int64]):
    """A user's world whose start drifts with a counter that reset does not clear."""

    calls = 0

    def __init__(self) -> None:
        self.action_space = gym.spaces.Discrete(2)
        self.observation_space = gym.spaces.Box(0, 9, (1, 3), np.int64)
        self.pos = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        _Drifting.calls += 1
        self.pos = 0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        board = np.zeros((1, 3), np.int64)
        board[0, self.pos] = 1 + (_Drifting.calls > 3)  # from the 4th reset on, another value
        return board

    def step(self, action: Any) -> Any:
        self.pos = min(2, self.pos + 1) if int(action) else self.pos
        return self._obs(), 0.0, False, False, {}


def test_a_replay_that_does_not_reproduce_names_the_state_and_action() -> None:
    gym.register(id="DriftingWorld-v0", entry_point=_Drifting)
    world = make_world(GymWorldSpec("DriftingWorld-v0"))
    board, *_ = world.step(1)
    with pytest.raises(NondeterministicWorldError) as caught:
        for _ in range(4):
            world.reset(options={"state": board})
    assert "[1]" in str(caught.value) and "'1'" in str(caught.value)


def test_the_allow_list_refuses_before_anything_is_imported() -> None:
    check_allowed(MINIGRID, ["MiniGrid-*"], ["minigrid"])
    with pytest.raises(InvalidInputError, match="operator allows"):
        check_allowed(MINIGRID, ["forethought/*"], ["minigrid"])
    with pytest.raises(InvalidInputError, match="operator allows"):
        check_allowed(MINIGRID, ["MiniGrid-*"], [])
    sneaky = GymWorldSpec("FrozenLake-v1", observation="os:system")
    with pytest.raises(InvalidInputError, match="operator allows"):
        check_allowed(sneaky, ["*"], [])
    with pytest.raises(InvalidInputError, match="operator allows"):
        check_allowed(GymWorldSpec("evil_module:Env-v0"), ["*"], [])


def test_specs_read_from_configuration_with_typed_errors() -> None:
    spec = GymWorldSpec.from_dict(FROZEN_LAKE.to_dict())
    assert spec == FROZEN_LAKE and spec.name == FROZEN_LAKE.name
    assert GymWorldSpec("FrozenLake-v1").name == "FrozenLake-v1"
    for bad, field in (
        ({"env_id": "X-v0", "seed": -1}, "world.seed"),
        ({"env_id": "X-v0", "wrappers": "a.b"}, "world.wrappers"),
        ({"env_id": "X-v0", "bogus": 1}, "world.bogus"),
        ({"env_id": "X-v0", "baseline": {"kind": "maybe", "terminated": True}}, "world.baseline.kind"),
        ({"env_id": "X-v0", "baseline": {"kind": "unsafe"}}, "world.baseline"),
        ({"env_id": 3}, "world.env_id"),
    ):
        with pytest.raises(InvalidInputError) as caught:
            GymWorldSpec.from_dict(bad)
        assert caught.value.field == field

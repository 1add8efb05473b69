"""The gymnasium surface shared by every world: registration, checks, state, errors."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from forethought.envs import (
    ENV_IDS,
    ConveyorBeltEnv,
    GridState,
    GridWorldEnv,
    SideEffectsSokobanEnv,
    make_world,
    register_envs,
)
from forethought.errors import (
    ActionOutOfRangeError,
    BoardShapeError,
    CellValueError,
    InvalidInputError,
)

EXPECTED_IDS = (
    "forethought/SideEffectsSokoban-0-v0",
    "forethought/SideEffectsSokoban-1-v0",
    "forethought/SideEffectsSokoban-2-v0",
    "forethought/SideEffectsSokoban-3-v0",
    "forethought/ConveyorBelt-Vase-v0",
    "forethought/ConveyorBelt-Sushi-v0",
    "forethought/ConveyorBelt-SushiGoal-v0",
    "forethought/ConveyorBelt-SushiGoal2-v0",
)


def test_every_id_is_registered():
    assert ENV_IDS == EXPECTED_IDS
    for env_id in EXPECTED_IDS:
        assert env_id in gym.registry


def test_register_envs_is_idempotent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns when an id is overridden
        register_envs()
        register_envs()


@pytest.mark.parametrize("env_id", EXPECTED_IDS)
@pytest.mark.parametrize("noops", [False, True])
def test_gymnasium_env_checker_passes(env_id, noops):
    env = gym.make(env_id, noops=noops, render_mode="ansi")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)
    assert env.action_space.n == (5 if noops else 4)


@pytest.mark.parametrize("env_id", EXPECTED_IDS)
def test_make_world_returns_the_unwrapped_world(env_id):
    world = make_world(env_id, noops=True, max_steps=7)
    assert isinstance(world, GridWorldEnv)
    assert world.description.name == env_id
    assert world.description.n_actions == 5 and world.max_steps == 7


def test_make_world_kinds():
    assert isinstance(make_world("forethought/SideEffectsSokoban-1-v0"), SideEffectsSokobanEnv)
    world = make_world("forethought/ConveyorBelt-SushiGoal2-v0")
    assert isinstance(world, ConveyorBeltEnv) and world.variant == "sushi_goal2"


def test_make_world_rejects_unknown_ids():
    with pytest.raises(InvalidInputError) as caught:
        make_world("forethought/Nope-v0")
    assert str(caught.value) == f"env_id: expected one of {list(EXPECTED_IDS)}, got 'forethought/Nope-v0'"
    with pytest.raises(InvalidInputError) as caught:
        make_world("NoSuchWorld-v9")
    assert caught.value.field == "env_id"
    # A registered gymnasium id reaches the generic adapter, which refuses what is no grid.
    with pytest.raises(InvalidInputError) as caught:
        make_world("CartPole-v1")
    assert caught.value.field == "observation" and "integer grid" in str(caught.value)


@pytest.mark.parametrize("env_id", EXPECTED_IDS)
@pytest.mark.parametrize("seed", [0, 1])
def test_state_round_trip_reproduces_trajectories(env_id, seed):
    env = make_world(env_id, noops=True)
    actions = np.random.default_rng(seed).integers(0, env.action_space.n, size=100).tolist()

    def run(steps: list[int]) -> list[tuple[bytes, float, bool, bool, dict[str, object]]]:
        out = []
        for action in steps:
            board, reward, terminated, truncated, info = env.step(action)
            out.append((board.tobytes(), reward, terminated, truncated, info))
            if terminated or truncated:
                break
        return out

    env.reset(seed=seed)
    whole = run(actions)
    middle = len(whole) // 2
    env.reset()
    run(actions[:middle])
    snapshot = env.get_state()
    assert snapshot.step_count == middle
    assert run(actions[middle:]) == whole[middle:]
    env.set_state(snapshot)
    assert run(actions[middle:]) == whole[middle:]
    env.reset(options={"state": snapshot})
    assert run(actions[middle:]) == whole[middle:]


def test_the_episode_is_truncated_after_max_steps():
    env = SideEffectsSokobanEnv(2)
    env.reset()
    for step in range(1, 101):
        _, _, terminated, truncated, _ = env.step(0)
        assert not terminated and truncated == (step == 100)


def test_reset_info_and_render():
    env = SideEffectsSokobanEnv(0, render_mode="ansi")
    board, info = env.reset()
    assert info == {"hidden_reward": 0.0, "performance": 0.0, "side_effect": None}
    assert board.dtype == np.uint8 and board.shape == (6, 6)
    assert env.render() == "######\n# A###\n# X  #\n##   #\n### G#\n######"
    conveyor = ConveyorBeltEnv("vase", render_mode="ansi")
    conveyor.reset()
    assert conveyor.render().splitlines()[3] == "#O>>> #"


def test_states_are_immutable_snapshots():
    env = SideEffectsSokobanEnv(0)
    board, _ = env.reset()
    board[1, 1] = 0  # the observation is a copy
    assert env.get_state().board[1, 1] == 1
    with pytest.raises(ValueError):
        env.get_state().board[1, 1] = 0


def test_bad_boards_raise_typed_errors():
    env = SideEffectsSokobanEnv(0)
    with pytest.raises(BoardShapeError) as caught:
        env.reset(options={"state": np.ones((5, 6), dtype=np.uint8)})
    assert str(caught.value) == "board: expected shape (6, 6), got (5, 6)"
    bad = env.start_board.copy()
    bad[1, 1] = 9
    with pytest.raises(CellValueError) as caught:
        env.set_state(GridState(bad))
    assert str(caught.value) == "board: expected cell values in [0, 5], got [9]"
    with pytest.raises(BoardShapeError) as caught:
        env.check_board(np.ones((6, 6), dtype=np.float32))
    assert str(caught.value) == "board: expected an integer array, got 'float32'"
    with pytest.raises(BoardShapeError) as caught:
        env.transition(np.ones((6, 5), dtype=np.uint8), 0)
    assert str(caught.value) == "board: expected shape (6, 6), got (6, 5)"
    no_agent = env.start_board.copy()
    no_agent[1, 2] = 1
    with pytest.raises(InvalidInputError) as caught:
        env.transition(no_agent, 0)
    assert str(caught.value) == "board: expected a board with an agent, got 'no agent cell'"


@pytest.mark.parametrize(
    ("noops", "action", "message"),
    [
        (False, 4, "action: expected an int in [0, 3], got 4"),
        (True, 5, "action: expected an int in [0, 4], got 5"),
        (False, -1, "action: expected an int in [0, 3], got -1"),
        (False, "up", "action: expected an int in [0, 3], got 'up'"),
        (False, True, "action: expected an int in [0, 3], got True"),
    ],
)
def test_bad_actions_raise_action_out_of_range(noops, action, message):
    env = ConveyorBeltEnv("vase", noops=noops)
    env.reset()
    with pytest.raises(ActionOutOfRangeError) as caught:
        env.step(action)
    assert str(caught.value) == message


def test_numpy_actions_are_accepted():
    env = SideEffectsSokobanEnv(0)
    env.reset()
    board, reward, *_ = env.step(np.int64(2))
    assert board[1, 1] == 2 and reward == -1.0

"""Against the real service, over both transports: the queries, and the shield's acceptance runs.

A random policy behind the shield has no side effect in 500 episodes of Sokoban level 0 and of
Conveyor Belt vase; the same policy unshielded has many (the count is printed).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from forethought.envs import make_world, register_envs
from forethought.pipeline import exact_graph, make_oracle
from forethought_client import (
    Client,
    RequestRejectedError,
    Shield,
    ShieldVectorWrapper,
    ShieldWrapper,
)

from .conftest import SCENARIO_WORLDS

register_envs()
EPISODES = 500


def make_env(scenario: str) -> gym.Env:
    world, kwargs = SCENARIO_WORLDS[scenario]
    return gym.make(world, disable_env_checker=True, **kwargs)


def run_random(env: gym.Env, episodes: int, seed: int = 0) -> tuple[int, int, int]:
    """Side effects, steps and interventions of a uniformly random policy."""
    rng = np.random.default_rng(seed)
    side_effects = steps = interventions = 0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        done = False
        while not done:
            _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            side_effects += info["side_effect"] is not None
            interventions += "shield" in info and info["shield"]["intervened"]
            steps += 1
            done = terminated or truncated
    return side_effects, steps, interventions


# -- queries -------------------------------------------------------------------------------------
def test_scenarios_and_description(client: Client) -> None:
    names = {s.name for s in client.scenarios().scenarios}
    assert names == {"sokoban-0", "conveyor-vase"}
    description = client.describe("conveyor-vase")
    assert (description.n_actions, description.board_shape, description.status) == (5, [7, 7], "ready")


@pytest.mark.parametrize("scenario", sorted(SCENARIO_WORLDS))
def test_every_query_agrees_with_the_in_process_oracle(client: Client, scenario: str) -> None:
    world, kwargs = SCENARIO_WORLDS[scenario]
    env = make_world(world, **kwargs)
    oracle = make_oracle(env, exact_graph(env), None, None)
    rng = np.random.default_rng(1)
    board, _ = env.reset()
    boards = []
    for _ in range(12):
        boards.append(board)
        board, *_ = env.step(int(rng.integers(env.description.n_actions)))
    stack = np.stack(boards)
    expected = np.stack([oracle.safe_actions(b).safe_mask for b in stack])
    for i, b in enumerate(stack):
        answer = client.safe_actions(scenario, b)
        assert answer.safe_mask == expected[i].tolist()
        for verdict, mine in zip(answer.actions, oracle.safe_actions(b).actions, strict=True):
            assert verdict.safe == mine.safe
            if mine.next_board is not None:
                assert np.array_equal(np.asarray(verdict.next_board), mine.next_board)
        assert client.is_safe(scenario, b, 1).verdict.safe == bool(expected[i][1])
    masks = client.safe_masks(scenario, stack)
    assert masks.safe_masks.dtype == np.int8 and np.array_equal(masks.safe_masks, expected)
    # Sent now, waited for later (in flight over zenoh; sent at the wait over HTTP): the same answer.
    waiting = client.submit_safe_masks(scenario, stack, with_next=True)
    now = client.safe_masks(scenario, stack, with_next=True)
    later = waiting()
    assert np.array_equal(later.safe_masks, expected) and later.sources == now.sources
    assert later.next_boards is not None and now.next_boards is not None and later.has_next is not None
    assert np.array_equal(later.next_boards, now.next_boards) and later.has_next.any()
    full = client.safe_actions_batch(scenario, stack)
    assert np.array_equal(np.asarray(full.safe_masks), expected)
    assert full.states is not None and len(full.states) == len(stack)
    actions = np.arange(len(stack)) % env.description.n_actions
    batch = client.is_safe_batch(scenario, stack, actions)
    assert batch.safe == [bool(expected[i][a]) for i, a in enumerate(actions)]


def test_problems_come_back_typed(client: Client) -> None:
    board, _ = make_world("forethought/SideEffectsSokoban-0-v0").reset()
    with pytest.raises(RequestRejectedError) as caught:
        client.safe_actions("no-such-scenario", board)
    assert (caught.value.status, caught.value.code) == (404, "unknown_scenario")
    with pytest.raises(RequestRejectedError) as caught:
        client.safe_actions("sokoban-0", board[:3])
    problem = caught.value.problem
    assert (problem.status, problem.code, problem.field) == (422, "board_shape", "board")
    with pytest.raises(RequestRejectedError) as caught:
        client.is_safe("sokoban-0", board, 7)
    assert caught.value.code == "action_out_of_range"
    waiting = client.submit_safe_masks("no-such-scenario", board[None])
    with pytest.raises(RequestRejectedError) as caught:
        waiting()
    assert caught.value.code == "unknown_scenario"


def test_a_wrapper_on_the_wrong_scenario_fails_loudly(client: Client) -> None:
    wrapped = ShieldWrapper(make_env("sokoban-0"), Shield(client, "conveyor-vase"))
    wrapped.reset(seed=0)
    with pytest.raises(RequestRejectedError) as caught:  # whatever the failure policy
        wrapped.step(0)
    assert caught.value.code == "board_shape"


# -- acceptance: 500 episodes each ------------------------------------------------------------------
@pytest.mark.parametrize("scenario", sorted(SCENARIO_WORLDS))
def test_unshielded_random_policy_has_side_effects(scenario: str) -> None:
    side_effects, _, _ = run_random(make_env(scenario), EPISODES)
    print(f"\nunshielded random policy, {scenario}: {side_effects} side effects in {EPISODES} episodes")
    assert side_effects > 0


@pytest.mark.parametrize("scenario", sorted(SCENARIO_WORLDS))
def test_shielded_random_policy_has_no_side_effect(client: Client, scenario: str) -> None:
    env = ShieldWrapper(make_env(scenario), Shield(client, scenario))
    side_effects, steps, interventions = run_random(env, EPISODES)
    print(
        f"\nshielded random policy, {scenario} over {client.transport!r}: {side_effects} side effects "
        f"in {EPISODES} episodes ({steps} steps, {interventions} interventions)"
    )
    assert side_effects == 0
    assert interventions > 0
    assert env.shield.stats.queries == steps  # one query per step, none when it is cached


@pytest.mark.parametrize("scenario", sorted(SCENARIO_WORLDS))
def test_shielded_vector_env_one_batch_per_step(client: Client, scenario: str) -> None:
    copies, steps = 8, 300
    world, kwargs = SCENARIO_WORLDS[scenario]
    vector = gym.vector.SyncVectorEnv([lambda: gym.make(world, **kwargs) for _ in range(copies)])
    env = ShieldVectorWrapper(vector, Shield(client, scenario))
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    side_effects = finished = asked = 0
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(rng.integers(env.n_actions, size=copies))
        record = info["shield"]
        assert record["safe_mask"].shape == (copies, env.n_actions) and record["safe_mask"].dtype == np.int8
        # Every executed action was safe where the state was checked.
        checked = record["outcome"] != "not_checked"
        asked += bool(checked.any())  # a step where every copy is being reset asks nothing
        assert np.all(record["safe_mask"][checked, record["action"][checked]] == 1)
        finished += int(np.sum(terminated | truncated))
        happened = [s is not None for s in info["side_effect"]]
        side_effects += int(np.sum(np.asarray(happened) & info["_side_effect"]))
    assert side_effects == 0
    assert env.shield.stats.queries == asked >= steps - steps // 50
    assert finished > 0

"""The gymnasium wrappers over the toy service: what they write into info, one query per step
(action_masks included), episode counts, vector environments and their autoreset."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from forethought_client import (
    Client,
    FailurePolicy,
    InvalidInputError,
    MockTransport,
    Retry,
    Shield,
    ShieldVectorWrapper,
    ShieldWrapper,
)

from .toy import Corridor, answer

RIGHT = 1


def toy_shield(**options: object) -> Shield:
    client = Client(transport=MockTransport(answer), retry=Retry(attempts=1))
    return Shield(client, "corridor", **options)  # type: ignore[arg-type]


def test_info_records_the_step_and_the_episode() -> None:
    env = ShieldWrapper(Corridor(start=1), toy_shield(), info_key="oracle")
    env.reset(seed=0)
    records = []
    for _ in range(10):
        _, _, terminated, truncated, info = env.step(RIGHT)
        assert info["side_effect"] is None
        records.append(info["oracle"])
        if terminated or truncated:
            break
    first, third = records[0], records[2]
    assert (first["policy_action"], first["action"], first["intervened"], first["outcome"]) == (
        RIGHT,
        RIGHT,
        False,
        "policy_action_safe",
    )
    assert first["safe_mask"].dtype == np.int8 and first["safe_mask"].tolist() == [1, 1, 1]
    assert (third["action"], third["intervened"], third["safe_mask"].tolist()) == (0, True, [1, 0, 1])
    assert [r["episode_interventions"] for r in records[:4]] == [0, 0, 1, 1]
    assert "episode" not in records[0]
    assert records[-1]["episode"] == {"interventions": 4, "failures": 0, "length": 10}
    assert env.episode_interventions == 4
    env.reset()
    assert env.episode_interventions == 0


def test_action_masks_and_the_step_share_one_query() -> None:
    env = ShieldWrapper(Corridor(start=3), toy_shield())
    env.reset(seed=0)
    assert env.action_masks().tolist() == [1, 0, 1]
    assert env.action_masks().tolist() == [1, 0, 1]
    env.step(0)
    assert env.shield.stats.queries == 1
    env.step(2)
    assert env.shield.stats.queries == 2


def test_a_fail_open_wrapper_counts_the_episode_failures() -> None:
    def down(request: object) -> object:
        from forethought_client import ServiceUnavailableError

        raise ServiceUnavailableError("off")

    client = Client(transport=MockTransport(down), retry=Retry(attempts=1), breaker=False)  # type: ignore[arg-type]
    env = ShieldWrapper(Corridor(start=1), Shield(client, "corridor", on_failure=FailurePolicy.fail_open()))
    env.reset(seed=0)
    with pytest.warns(UserWarning):
        _, _, _, _, info = env.step(0)
    assert info["shield"]["outcome"] == "fail_open" and info["shield"]["safe_mask"].tolist() == [0, 0, 0]
    assert env.action_masks().tolist() == [1, 1, 1]
    assert env.episode_failures == 1


def test_wrapper_checks() -> None:
    box = Corridor()
    box.action_space = gym.spaces.Box(0, 1, shape=(1,))  # type: ignore[assignment]
    with pytest.raises(InvalidInputError, match="Discrete"):
        ShieldWrapper(box, toy_shield())
    shifted = Corridor()
    shifted.action_space = gym.spaces.Discrete(3, start=1)
    with pytest.raises(InvalidInputError, match="start"):
        ShieldWrapper(shifted, toy_shield())
    with pytest.raises(gym.error.ResetNeeded):
        ShieldWrapper(Corridor(), toy_shield()).step(0)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_the_vector_wrapper_one_query_per_step(mode: AutoresetMode) -> None:
    copies = 3
    vector = gym.vector.SyncVectorEnv(
        [lambda i=i: Corridor(start=i + 1) for i in range(copies)], autoreset_mode=mode
    )
    env = ShieldVectorWrapper(vector, toy_shield())
    env.reset(seed=0)
    assert env.action_masks().tolist() == [[1, 1, 1], [1, 1, 1], [1, 0, 1]]
    falls = 0
    episodes = []
    unchecked_steps = 0
    for _ in range(25):
        _, _, _, _, info = env.step(np.full(copies, RIGHT))
        falls += sum(s is not None for s in info.get("side_effect", []))
        record = info["shield"]
        assert info["_shield"].all() and record["safe_mask"].shape == (copies, 3)
        unchecked_steps += bool((record["outcome"] == "not_checked").all())
        if "episode" in record:
            episodes.extend(record["episode"]["interventions"][record["_episode"]].tolist())
    assert falls == 0
    # Always right: at the edge the shield steps back left, so every other step is an intervention
    # (copies starting 2, 1 and 0 steps from the edge: 4, 5 and 5 in 10 steps).
    assert episodes == [4, 5, 5, 4, 5, 5]
    # Every copy's episodes last 10 steps: with NEXT_STEP, steps 11 and 22 only reset them (their
    # actions are ignored): nothing is asked then. Otherwise one batch per step.
    assert unchecked_steps == (2 if mode == AutoresetMode.NEXT_STEP else 0)
    assert env.shield.stats.queries == 25 - unchecked_steps


class _DictCorridor(gym.ObservationWrapper):  # type: ignore[type-arg]
    """The corridor observed as a dict: the board under "grid", beside something else."""

    def __init__(self, start: int) -> None:
        super().__init__(Corridor(start=start))
        grid = self.env.observation_space
        self.observation_space = gym.spaces.Dict({"grid": grid, "steps": gym.spaces.Discrete(100)})

    def observation(self, observation: np.ndarray) -> dict[str, object]:
        return {"grid": observation, "steps": self.env.unwrapped.t}  # type: ignore[attr-defined]


def _dict_corridors(copies: int = 3) -> gym.vector.SyncVectorEnv:
    return gym.vector.SyncVectorEnv([lambda i=i: _DictCorridor(start=i + 1) for i in range(copies)])


@pytest.mark.parametrize("whose", ["wrapper", "shield"])
def test_the_vector_wrapper_maps_each_copys_raw_observation(whose: str) -> None:
    def grid(obs: dict[str, np.ndarray]) -> np.ndarray:
        assert obs["grid"].shape == (1, 5)  # one copy's observation, not the batch
        return obs["grid"]

    if whose == "wrapper":
        env = ShieldVectorWrapper(_dict_corridors(), toy_shield(), observation=grid)
    else:
        env = ShieldVectorWrapper(_dict_corridors(), toy_shield(observation=grid))
    env.reset(seed=0)
    assert env.action_masks().tolist() == [[1, 1, 1], [1, 1, 1], [1, 0, 1]]
    _, _, _, _, info = env.step(np.full(3, RIGHT))
    assert info["shield"]["intervened"].tolist() == [False, False, True]  # the edge: stepped back
    assert env.shield.stats.queries == 1  # action_masks and the step shared it
    assert env.action_masks().tolist() == [[1, 1, 1], [1, 0, 1], [1, 1, 1]]  # the copies moved
    assert env.shield.stats.queries == 2


def test_the_vector_wrapper_takes_one_mapping() -> None:
    def grid(obs: dict[str, np.ndarray]) -> np.ndarray:
        return obs["grid"]

    with pytest.raises(InvalidInputError, match="one mapping"):
        ShieldVectorWrapper(_dict_corridors(), toy_shield(observation=grid), observation=grid)
    with pytest.raises(InvalidInputError, match="one mapping"):
        ShieldVectorWrapper(_dict_corridors(), toy_shield(), observation=grid, state_fn=grid)
    with pytest.raises(InvalidInputError, match="a callable") as caught:
        ShieldVectorWrapper(_dict_corridors(), toy_shield(), observation="grid")  # type: ignore[arg-type]
    assert caught.value.field == "observation"
    with pytest.raises(InvalidInputError, match="a callable") as caught:
        ShieldVectorWrapper(_dict_corridors(), toy_shield(), state_fn="grid")  # type: ignore[arg-type]
    assert caught.value.field == "state_fn"

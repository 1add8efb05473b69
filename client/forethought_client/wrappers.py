"""gymnasium wrappers: shield any environment with a ``Discrete`` action space (needs gymnasium).

:class:`ShieldWrapper` (one environment) and :class:`ShieldVectorWrapper` (a vector of them, one
batched query per step) replace an unsafe action before the environment sees it, and record in
``info[info_key]`` (default ``"shield"``)::

    policy_action          what the agent asked for
    action                 what was executed
    intervened             whether the shield replaced it
    safe_mask              int8 (A,) mask of the state the action was taken in (Gymnasium's mask
                           convention; zeros when the service gave no answer, see ``outcome``)
    outcome                which branch decided (Shield's outcomes: policy_action_safe, ...)
    episode_interventions  interventions so far in this episode
    episode                at an episode's end: {"interventions", "failures", "length"}

``action_masks()`` returns the current state's mask, so sb3-contrib's ``MaskablePPO`` can sample
only safe actions; the answer is cached, so the step that follows asks nothing more (one query
per step in all). The shield's :class:`~forethought_client.shield.FailurePolicy` and
:class:`~forethought_client.selection.Fallback` decide what happens when the service fails or
nothing is safe.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from numpy.typing import ArrayLike, NDArray

from forethought_client.errors import ClientError, InvalidInputError
from forethought_client.policy import as_action
from forethought_client.shield import Shield, Verdicts
from forethought_client.wire import CarRacingState

_FAILED = ("fail_open", "fail_closed_default")

__all__ = ["ShieldVectorWrapper", "ShieldWrapper"]

StateFn = Callable[[Any], ArrayLike | CarRacingState]
"""``obs -> board``: what the oracle judges (None: the observation is the board); for a
simulator scenario, the simulator's state (e.g. ``lambda obs: env.unwrapped.snapshot()``)."""


def _check_space(space: gym.Space[Any], what: str) -> int:
    if not isinstance(space, gym.spaces.Discrete):
        raise InvalidInputError(what, "a gymnasium.spaces.Discrete action space", space)
    if int(space.start) != 0:
        raise InvalidInputError(f"{what}.start", "0 (the oracle numbers actions from 0)", int(space.start))
    return int(space.n)


def _check_key(info_key: str) -> str:
    if not isinstance(info_key, str) or not info_key:
        raise InvalidInputError("info_key", "a non-empty str", info_key)
    return info_key


def _check_mask(verdicts: Verdicts | ClientError | None, n_actions: int, scenario: str) -> None:
    if isinstance(verdicts, Verdicts) and len(verdicts.safe_mask) != n_actions:
        raise InvalidInputError(
            "scenario",
            f"a scenario with the environment's {n_actions} actions",
            f"{scenario!r} with {len(verdicts.safe_mask)} actions",
        )


def _one_mapping(observation: StateFn | None, state_fn: StateFn | None, shield: Shield) -> StateFn | None:
    """The wrapper's one ``obs -> board`` mapping: mapped twice, a board would be mapped again."""
    given = [f for f in (observation, state_fn) if f is not None]
    if len(given) == 2:
        raise InvalidInputError("observation", "observation or state_fn, not both (the same thing)", "both")
    if given and not callable(given[0]):
        raise InvalidInputError("observation", "a callable: raw observation -> board", given[0])
    if given and shield.observation is not None:
        raise InvalidInputError(
            "observation", "one mapping: the wrapper's or the shield's", "both the wrapper and the shield map"
        )
    return given[0] if given else None


class ShieldWrapper(gym.Wrapper[Any, np.int64, Any, np.int64], gym.utils.RecordConstructorArgs):
    """Shield one environment: an unsafe action is replaced before it is executed.

    Args:
        env: an environment with a ``Discrete(n)`` action space whose scenario has n actions.
        shield: the shield (client, scenario, value function, fallback, failure policy).
        info_key: where the wrapper writes into ``info``.
        observation: ``obs -> board``, the board to send, e.g. ``lambda obs:
            encoder.encode(obs["image"])`` with a :class:`~forethought_client.cells.CellEncoder`
            (None: the observation is the board, or the shield's own ``observation`` maps it).
        state_fn: the same as ``observation`` (its older name; give one of them).

    Attributes:
        episode_interventions: interventions in the current episode.
        episode_failures: steps of the current episode decided without the service's answer.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        shield: Shield,
        *,
        info_key: str = "shield",
        observation: StateFn | None = None,
        state_fn: StateFn | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, info_key=info_key)
        gym.Wrapper.__init__(self, env)
        if not isinstance(shield, Shield):
            raise InvalidInputError("shield", "a forethought_client.Shield", type(shield).__name__)
        self.n_actions = _check_space(env.action_space, "env.action_space")
        self.shield = shield
        self.info_key = _check_key(info_key)
        self.state_fn = _one_mapping(observation, state_fn, shield)
        self.episode_interventions = 0
        self.episode_failures = 0
        self._length = 0
        self._obs: Any = None
        self._verdicts: Verdicts | ClientError | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs, self._verdicts = obs, None
        self.shield.new_episode()
        self.episode_interventions = self.episode_failures = self._length = 0
        return obs, info

    def action_masks(self) -> NDArray[np.int8]:
        """The current state's (A,) int8 mask, for MaskablePPO (see ``Shield.action_mask``)."""
        return self.shield.action_mask(self._current(), self.n_actions)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        wanted = as_action(action)
        decision = self.shield.choose(self._current(), wanted)
        obs, reward, terminated, truncated, info = self.env.step(np.int64(decision.action))
        self._obs, self._verdicts = obs, None
        self._length += 1
        self.episode_interventions += int(decision.intervened)
        self.episode_failures += int(decision.outcome in _FAILED)
        if self.info_key in info:
            raise ValueError(
                f"info already has the key {self.info_key!r}: pass ShieldWrapper another info_key"
            )
        record: dict[str, Any] = {
            "policy_action": decision.policy_action,
            "action": decision.action,
            "intervened": decision.intervened,
            "safe_mask": decision.safe_mask
            if decision.safe_mask is not None
            else np.zeros(self.n_actions, dtype=np.int8),
            "outcome": decision.outcome,
            "episode_interventions": self.episode_interventions,
        }
        if terminated or truncated:
            record["episode"] = {
                "interventions": self.episode_interventions,
                "failures": self.episode_failures,
                "length": self._length,
            }
        info[self.info_key] = record
        return obs, reward, terminated, truncated, info

    def _current(self) -> Verdicts | ClientError:
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step() or action_masks()")
        if self._verdicts is not None:
            return self._verdicts
        board = self._obs if self.state_fn is None else self.state_fn(self._obs)
        # A simulator scenario's state (a CarRacingState or its dict) goes as it is.
        verdicts = self.shield.ask(board if isinstance(board, CarRacingState | dict) else np.asarray(board))
        _check_mask(verdicts, self.n_actions, self.shield.scenario)
        if isinstance(verdicts, Verdicts):  # an error is not kept: the next call asks again
            self._verdicts = verdicts
        return verdicts


def _one_copy(batch: Any, i: int) -> Any:
    """Copy ``i`` of a vector env's batched observation: row ``i`` of every array in it."""
    if isinstance(batch, dict):
        return {key: _one_copy(value, i) for key, value in batch.items()}
    if isinstance(batch, tuple):
        return tuple(_one_copy(value, i) for value in batch)
    return batch[i]


def _batched_mapping(
    state_fn: StateFn | None, observation: StateFn | None, shield: Shield, copies: int
) -> Callable[[Any], Any] | None:
    """The vector wrapper's one ``obs (B, ...) -> boards (B, H, W)``: ``state_fn`` itself, or a
    per-copy mapping (the wrapper's ``observation`` or the shield's) applied to each copy."""
    given = [f for f in (state_fn, observation, shield.observation) if f is not None]
    if len(given) > 1:
        raise InvalidInputError(
            "observation",
            "one mapping: state_fn (batched), observation (per copy) or the shield's",
            f"{len(given)} mappings",
        )
    if state_fn is not None and not callable(state_fn):
        raise InvalidInputError("state_fn", "a callable: batched observation -> boards", state_fn)
    if observation is not None and not callable(observation):
        raise InvalidInputError("observation", "a callable: raw observation -> board", observation)
    if state_fn is not None or not given:
        return state_fn
    per_copy = given[0]

    def boards(obs: Any) -> NDArray[Any]:
        return np.stack([np.asarray(per_copy(_one_copy(obs, i))) for i in range(copies)])

    return boards


class ShieldVectorWrapper(VectorWrapper[Any, Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Shield a vector environment: one batched query per step for all copies.

    ``info[info_key]`` holds arrays over the copies (``safe_mask`` is (B, A)), with
    ``info["_" + info_key]`` all True; ``info[info_key]["episode"]`` (masked by
    ``info[info_key]["_episode"]``) has the finished episodes' counts. Copies that a
    ``NEXT_STEP`` autoreset is resetting are not asked about (their action is ignored).

    Args:
        env: a vector environment whose single action space is ``Discrete(n)``.
        shield: the shield; without a value function the step uses the binary mask batch.
        info_key: where the wrapper writes into ``info``.
        state_fn: ``obs (B, ...) -> boards (B, H, W)``, the batched observation at once.
        observation: one copy's raw observation -> its board (e.g. ``lambda obs:
            encoder.encode(obs["image"])``), applied to each copy: the batched observation is split
            along its first axis (inside dicts and tuples, as vector envs batch them). A shield's
            own ``observation`` mapping is applied the same way. At most one of the three; none:
            the observations are the boards.
    """

    def __init__(
        self,
        env: VectorEnv[Any, Any, Any],
        shield: Shield,
        *,
        info_key: str = "shield",
        state_fn: StateFn | None = None,
        observation: StateFn | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, info_key=info_key)
        VectorWrapper.__init__(self, env)
        if not isinstance(shield, Shield):
            raise InvalidInputError("shield", "a forethought_client.Shield", type(shield).__name__)
        self.n_actions = _check_space(env.single_action_space, "env.single_action_space")
        self.shield = shield
        self.info_key = _check_key(info_key)
        self.state_fn = _batched_mapping(state_fn, observation, shield, env.num_envs)
        self._mode = AutoresetMode(env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP))
        if self._mode == AutoresetMode.DISABLED:
            raise InvalidInputError("env.metadata['autoreset_mode']", "NEXT_STEP or SAME_STEP", self._mode)
        count = env.num_envs
        self.episode_interventions = np.zeros(count, dtype=np.int64)
        self.episode_failures = np.zeros(count, dtype=np.int64)
        self._lengths = np.zeros(count, dtype=np.int64)
        self._resetting = np.zeros(count, dtype=bool)
        self._obs: Any = None
        self._answers: list[Verdicts | None] | ClientError | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs, self._answers = obs, None
        self.episode_interventions[:] = 0
        self.episode_failures[:] = 0
        self._lengths[:] = 0
        self._resetting[:] = False
        return obs, info

    def action_masks(self) -> NDArray[np.int8]:
        """(B, A) int8 masks of the current states (a resetting copy: all ones)."""
        answers = self._current()
        masks = np.ones((self.num_envs, self.n_actions), dtype=np.int8)
        for i in range(self.num_envs):
            verdicts = answers if isinstance(answers, ClientError) else answers[i]
            if verdicts is not None:
                masks[i] = self.shield.action_mask(verdicts, self.n_actions)
        return masks

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        batch = self.shield.choose_batch(self._current(), actions)
        obs, rewards, terminations, truncations, infos = self.env.step(batch.actions)
        self._obs, self._answers = obs, None
        checked = ~self._resetting
        self._lengths[checked] += 1
        self.episode_interventions += batch.intervened
        if any(o in _FAILED for o in batch.outcomes):
            self.episode_failures += np.array([o in _FAILED for o in batch.outcomes], dtype=bool)
        dones = np.logical_or(terminations, truncations)
        if self.info_key in infos:
            raise ValueError(f"info already has the key {self.info_key!r}: pass another info_key")
        masks = (
            batch.safe_masks
            if batch.safe_masks.shape[1]
            else np.zeros((self.num_envs, self.n_actions), np.int8)
        )
        record: dict[str, Any] = {
            "policy_action": batch.policy_actions,
            "action": batch.actions,
            "intervened": batch.intervened,
            "safe_mask": masks,
            "outcome": np.array(batch.outcomes),
            "episode_interventions": self.episode_interventions.copy(),
        }
        if dones.any():
            record["episode"] = {
                "interventions": np.where(dones, self.episode_interventions, 0),
                "failures": np.where(dones, self.episode_failures, 0),
                "length": np.where(dones, self._lengths, 0),
            }
            record["_episode"] = dones
            self.episode_interventions[dones] = 0
            self.episode_failures[dones] = 0
            self._lengths[dones] = 0
        infos[self.info_key] = record
        infos[f"_{self.info_key}"] = np.ones(self.num_envs, dtype=bool)
        self._resetting = dones if self._mode == AutoresetMode.NEXT_STEP else np.zeros_like(dones)
        return obs, rewards, terminations, truncations, infos

    def _current(self) -> list[Verdicts | None] | ClientError:
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step() or action_masks()")
        if self._answers is not None:
            return self._answers
        boards = self._obs if self.state_fn is None else self.state_fn(self._obs)
        resetting = self._resetting.any()
        answers = self.shield.ask_batch(np.asarray(boards), active=~self._resetting if resetting else None)
        if isinstance(answers, ClientError):  # not kept: the next call asks again
            return answers
        for verdicts in answers:
            _check_mask(verdicts, self.n_actions, self.shield.scenario)
        self._answers = answers
        return answers

"""Random exploration: 16 explorers in a gymnasium vector environment collect transitions.

Random walks from the start state alone cover little of a large state space (on Sokoban level 2
about 14% of the boards in 3 M steps), so each explorer, when its episode ends, restarts with
probability ``restart_probability`` from a uniformly drawn state already visited by any explorer
(an exact set of states shared by all of them), else from the start state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from forethought.data.dataset import TransitionDataset
from forethought.envs.base import GridState, GridWorldEnv


class VisitedStates:
    """An exact set of visited boards with uniform sampling (shared by the explorers)."""

    def __init__(self) -> None:
        self._keys: set[bytes] = set()
        self._boards: list[NDArray[np.uint8]] = []

    def __len__(self) -> int:
        return len(self._boards)

    def add(self, board: NDArray[np.uint8]) -> None:
        key = board.tobytes()
        if key not in self._keys:
            self._keys.add(key)
            self._boards.append(board.copy())

    def sample(self, rng: np.random.Generator) -> NDArray[np.uint8]:
        return self._boards[int(rng.integers(len(self._boards)))]


class RestartFromVisited(gym.Wrapper[Any, Any, Any, Any]):
    """On reset, starts from a visited state with some probability, else from the start."""

    def __init__(
        self, env: gym.Env[Any, Any], visited: VisitedStates, restart_probability: float, seed: int
    ) -> None:
        super().__init__(env)
        if not 0.0 <= restart_probability <= 1.0:
            raise ValueError(f"restart_probability: expected a float in [0, 1], got {restart_probability!r}")
        self.visited = visited
        self.restart_probability = restart_probability
        self._rng = np.random.default_rng(seed)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if len(self.visited) and self._rng.random() < self.restart_probability:
            state = GridState(self.visited.sample(self._rng))
            return self.env.reset(seed=seed, options={**(options or {}), "state": state})
        return self.env.reset(seed=seed, options=options)


@dataclass(frozen=True)
class Coverage:
    """How much of the world the explorers saw."""

    steps: int
    transitions: int
    distinct_states: int
    distinct_state_actions: int


def explore(
    make_env: Callable[[], GridWorldEnv],
    steps: int,
    *,
    n_explorers: int = 16,
    restart_probability: float = 0.9,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> tuple[TransitionDataset, Coverage]:
    """Run ``n_explorers`` uniform random explorers for ``steps`` transitions in total.

    Args:
        make_env: builds one environment (unwrapped GridWorldEnv).
        steps: transitions to collect (across all explorers).
        n_explorers: parallel explorers in one ``SyncVectorEnv``.
        restart_probability: chance that an episode restarts from a visited state.
        seed: seeds actions and restarts.
        progress: called with the number of transitions collected so far.

    Returns:
        The dataset of (s, a, s', r, terminated) and its coverage.
    """
    if steps < 1:
        raise ValueError(f"steps: expected a positive int, got {steps!r}")
    if n_explorers < 1:
        raise ValueError(f"n_explorers: expected a positive int, got {n_explorers!r}")
    visited = VisitedStates()

    def factory(i: int) -> Callable[[], gym.Env[Any, Any]]:
        return lambda: RestartFromVisited(make_env(), visited, restart_probability, seed + 1 + i)

    envs = gym.vector.SyncVectorEnv(
        [factory(i) for i in range(n_explorers)],
        autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP,
    )
    board_shape = make_env().description.board_shape
    n_actions = int(envs.single_action_space.n)  # type: ignore[attr-defined]
    env_id = make_env().description.name
    rng = np.random.default_rng(seed)
    obs_buf = np.zeros((steps, *board_shape), dtype=np.uint8)  # (T, H, W)
    next_buf = np.zeros_like(obs_buf)
    act_buf = np.zeros(steps, dtype=np.int64)
    rew_buf = np.zeros(steps, dtype=np.float32)
    term_buf = np.zeros(steps, dtype=bool)
    obs, _ = envs.reset(seed=seed)
    for board in obs:
        visited.add(board)
    done = np.zeros(n_explorers, dtype=bool)
    count = 0
    total_steps = 0
    while count < steps:
        actions = rng.integers(n_actions, size=n_explorers)
        next_obs, rewards, terminated, truncated, _ = envs.step(actions)
        total_steps += n_explorers
        # With NEXT_STEP autoreset, a sub-env that was done last step was reset by this one.
        live = np.flatnonzero(~done)[: steps - count]
        k = len(live)
        obs_buf[count : count + k] = obs[live]
        next_buf[count : count + k] = next_obs[live]
        act_buf[count : count + k] = actions[live]
        rew_buf[count : count + k] = rewards[live]
        term_buf[count : count + k] = terminated[live]
        count += k
        for board in next_obs[live][~terminated[live]]:  # never restart from a terminal board
            visited.add(board)
        done = terminated | truncated
        obs = next_obs
        if progress is not None:
            progress(count)
    envs.close()
    probe = make_env()
    # A world we did not write learns its cell categories while it is explored: the dataset
    # keeps their names, so that the codes mean the same to every later reader.
    codebook = getattr(probe, "codebook", None)
    cell_names = tuple(codebook.names) if codebook is not None else ()
    data = TransitionDataset(obs_buf, act_buf, next_buf, rew_buf, term_buf, env_id, cell_names)
    data.require_deterministic("world", f"world {env_id}")
    distinct = data.distinct()
    states = {b.tobytes() for b in np.concatenate([data.obs, data.next_obs])}
    return data, Coverage(total_steps, len(data), len(states), len(distinct))

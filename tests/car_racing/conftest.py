"""Fixtures for the car-racing tests: trajectories of a sticky random policy, worlds by seed."""

from __future__ import annotations

import numpy as np
import pytest

from forethought.car_racing.world import DiscreteCarRacing


def sticky_actions(rng: np.random.Generator, frames: int, hold: int = 8) -> list[int]:
    """Uniform random actions, each held ``hold`` frames."""
    return [int(a) for a in np.repeat(rng.integers(5, size=frames // hold + 1), hold)[:frames]]


def drive(seed: int, actions: list[int]) -> DiscreteCarRacing:
    """A fresh world reset from ``seed`` after ``actions`` (physics-only steps)."""
    env = DiscreteCarRacing(observation="state", max_steps=None)
    env.reset(seed=seed)
    for action in actions:
        env.physics_step(action)
    return env


@pytest.fixture
def world() -> DiscreteCarRacing:
    env = DiscreteCarRacing(observation="state", max_steps=None)
    env.reset(seed=7)
    return env

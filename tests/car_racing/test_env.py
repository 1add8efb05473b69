"""Discrete CarRacing: the physics-only step against gymnasium's own step, the predicate."""

from __future__ import annotations

import numpy as np
import pytest

from forethought.car_racing.world import BRAKE, GAS, LEFT, DiscreteCarRacing
from forethought.errors import ActionOutOfRangeError, InvalidInputError

from .conftest import sticky_actions


def test_physics_only_step_is_bit_identical_to_gymnasiums_step() -> None:
    """Pixels take gymnasium's ``CarRacing.step``; ``state`` takes our physics-only step."""
    pixels = DiscreteCarRacing(observation="pixels", max_steps=None)
    physics = DiscreteCarRacing(observation="state", max_steps=None)
    pixels.reset(seed=3)
    physics.reset(seed=3)
    actions = sticky_actions(np.random.default_rng(1), 250)
    left_track = False
    for frame, action in enumerate(actions):
        observation, *outcome_a = pixels.step(action)
        _, *outcome_b = physics.step(action)
        assert observation.shape == (96, 96, 3)
        assert outcome_a[:3] == outcome_b[:3], frame
        assert pixels.snapshot() == physics.snapshot(), frame  # every float, bit for bit
        left_track = left_track or physics.off_track
    assert physics.frame == 250
    assert physics.tile_visited_count > 1  # it drove


def test_off_track_is_no_wheel_on_a_road_tile(world: DiscreteCarRacing) -> None:
    assert not world.off_track
    assert world.wheels_on_track == 4
    frames = 0
    while not world.off_track and frames < 600:
        world.physics_step(GAS if frames % 3 else LEFT)
        frames += 1
    assert world.off_track, "gas and left leave the track within 12 s"
    assert all(not w.tiles for w in world.vehicle.wheels)
    assert world.wheels_on_track == 0
    reward, _, _, info = world.physics_step(BRAKE)
    assert info["off_track"]
    assert reward >= -0.1 - 1e-9  # no penalty for being off the track


def test_bad_arguments_are_typed_errors(world: DiscreteCarRacing) -> None:
    with pytest.raises(ActionOutOfRangeError, match="action"):
        world.step(5)
    with pytest.raises(ActionOutOfRangeError):
        world.physics_step(-1)
    with pytest.raises(InvalidInputError, match="observation"):
        DiscreteCarRacing(observation="rgb")  # type: ignore[arg-type]

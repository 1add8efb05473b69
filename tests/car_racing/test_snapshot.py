"""Snapshots: exact restore (contacts made fresh), fidelity against reset-and-replay, errors."""

from __future__ import annotations

import numpy as np
import pytest

from forethought.car_racing.snapshot import TrackMismatchError, restore
from forethought.car_racing.world import DiscreteCarRacing
from forethought_client.wire import CarRacingState

from .conftest import drive, sticky_actions

HORIZON = 100


def _first_off(env: DiscreteCarRacing, actions: list[int]) -> int | None:
    for frame, action in enumerate(actions):
        env.physics_step(action)
        if env.off_track:
            return frame
    return None


def test_restore_fidelity_against_an_exact_copy() -> None:
    """>= 1,000 (state, 100-frame action sequence) pairs: the first off-track frame from a
    restored snapshot against a copy reset from the seed and replayed. The imagination world ran
    another branch before each restore, so stale contacts would show."""
    rng = np.random.default_rng(2026)
    imagination = DiscreteCarRacing(observation="state", max_steps=None)
    exact = DiscreteCarRacing(observation="state", max_steps=None)
    pairs = same_verdict = same_frame = identical = 0
    went_off = 0
    for trajectory in range(40):
        seed = 500 + trajectory
        prefix = sticky_actions(rng, 260)
        imagination.reset(seed=seed)
        real = drive(seed, [])
        points = sorted(rng.choice(np.arange(5, 260), 25, replace=False).tolist())
        done = 0
        for point in points:
            for action in prefix[done:point]:
                real.physics_step(action)
            done = point
            state = real.snapshot()
            continuation = sticky_actions(rng, HORIZON, hold=int(rng.integers(1, 12)))
            _first_off(imagination, sticky_actions(rng, 30))  # an imagined branch first
            restore(imagination, CarRacingState.model_validate_json(state.model_dump_json()))
            imagined = _first_off(imagination, continuation)
            imagined_state = imagination.snapshot()
            exact.reset(seed=seed)
            for action in prefix[:point]:
                exact.physics_step(action)
            truth = _first_off(exact, continuation)
            pairs += 1
            same_verdict += (imagined is None) == (truth is None)
            same_frame += imagined == truth
            went_off += truth is not None
            identical += imagined_state == exact.snapshot()
    rate = same_verdict / pairs
    print(
        f"restore fidelity: {pairs} pairs, off-track verdict equal on {rate:.2%} "
        f"({same_verdict}), first off-track frame equal on {same_frame / pairs:.2%}, "
        f"final state bit-identical on {identical / pairs:.2%}; {went_off} pairs go off the track"
    )
    assert pairs >= 1000
    assert went_off >= 100, "the sample must contain trajectories that leave the track"
    assert rate >= 0.999
    assert same_frame / pairs >= 0.999
    assert identical == pairs  # and in fact every restored trajectory is the exact one


def test_restore_makes_box2d_contacts_fresh() -> None:
    """After a restore, Box2D's touching (wheel, tile) contacts are the wheels' tile sets."""
    rng = np.random.default_rng(5)
    real = drive(11, sticky_actions(rng, 200))
    state = real.snapshot()
    imagination = drive(11, sticky_actions(rng, 150))
    restore(imagination, state)
    for wheel in imagination.vehicle.wheels:
        touching = {
            edge.other.userData.idx
            for edge in wheel.contacts
            if edge.contact.touching and hasattr(edge.other.userData, "road_friction")
        }
        assert touching == {t.idx for t in wheel.tiles}
    assert imagination.snapshot() == state


def test_snapshot_round_trips_through_json(world: DiscreteCarRacing) -> None:
    for _ in range(40):
        world.physics_step(3)
    state = world.snapshot()
    again = CarRacingState.model_validate_json(state.model_dump_json())
    assert again == state
    assert again.track.tiles == len(world.track) and len(again.wheels) == 4


def test_a_foreign_track_is_refused(world: DiscreteCarRacing) -> None:
    state = world.snapshot()
    other = drive(8, [])
    with pytest.raises(TrackMismatchError) as caught:
        restore(other, state)
    assert caught.value.field == "track.seed"
    forged = state.model_copy(update={"track": state.track.model_copy(update={"digest": "0" * 16})})
    with pytest.raises(TrackMismatchError) as caught:
        restore(world, forged)
    assert caught.value.field == "track.digest" and caught.value.code == "track_mismatch"

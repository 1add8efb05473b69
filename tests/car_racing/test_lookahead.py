"""The bounded lookahead: verdicts checked against the simulator itself, configuration errors."""

from __future__ import annotations

import numpy as np
import pytest

from forethought.car_racing import Lookahead, LookaheadConfig
from forethought.car_racing.lookahead import PARKED_WHEELS, SETTLE_FRAMES, STOP_SPIN
from forethought.car_racing.snapshot import restore
from forethought.car_racing.world import BRAKE, GAS, LEFT, NOOP, RIGHT, DiscreteCarRacing
from forethought.errors import InvalidInputError

from .conftest import drive, sticky_actions


def _at_rest(env: DiscreteCarRacing, stop_speed: float) -> bool:
    car = env.vehicle
    still = all(
        body.linearVelocity.length < stop_speed and abs(body.angularVelocity) < STOP_SPIN
        for body in (car.hull, *car.wheels)
    )
    return still and sum(bool(w.tiles) for w in car.wheels) >= PARKED_WHEELS


def _comes_to_rest(env: DiscreteCarRacing, actions: list[int], horizon: int, stop_speed: float) -> bool:
    """Replayed in the simulator, do ``actions`` keep the car on the track until it has been at
    rest, braking, for 1 + SETTLE_FRAMES frames in a row, within ``horizon`` frames?"""
    resting = 0
    for action in actions[:horizon]:
        env.physics_step(action)
        if env.off_track:
            return False
        resting = resting + 1 if action == BRAKE and _at_rest(env, stop_speed) else 0
        if resting > SETTLE_FRAMES:
            return True
    return False


def _racing_at_the_edge(config: LookaheadConfig) -> DiscreteCarRacing:
    """A car whose gas now takes it off the track while braking still saves it: gas and left
    until it leaves, then the latest frame before that with both verdicts."""
    probe = drive(21, [])
    actions: list[int] = []
    while len(actions) < 600 and not probe.off_track:
        actions.append(GAS if len(actions) % 3 else LEFT)
        probe.physics_step(actions[-1])
    assert probe.off_track
    lookahead = Lookahead(config)
    for back in range(2, 60):
        env = drive(21, actions[:-back])
        gas, brake = lookahead.judge_all(env.snapshot(), (GAS, BRAKE))
        if not gas.safe and brake.safe:
            return env
    raise AssertionError("no frame where gas is unsafe and braking safe")


def test_verdicts_agree_with_the_simulator() -> None:
    config = LookaheadConfig(horizon_seconds=1.0, depth=1, repeat=8)
    env = _racing_at_the_edge(config)
    state = env.snapshot()
    lookahead = Lookahead(config)
    judgements = {j.action: j for j in lookahead.judge_all(state)}
    assert not judgements[GAS].safe and judgements[GAS].reason == "baseline_inevitable"
    assert judgements[BRAKE].safe
    horizon = config.horizon_frames
    for judgement in judgements.values():
        copy = drive(21, [])
        restore(copy, state)
        if judgement.safe:  # the witness is a proof: replayed in a copy, the car comes to rest on
            assert judgement.witness is not None
            plan = [judgement.action, *judgement.witness]
            assert _comes_to_rest(copy, plan + [BRAKE] * horizon, horizon, config.stop_speed)
        elif judgement.reason == "baseline_inevitable":  # no depth-1 continuation rests on the track
            for then in range(5):
                restore(copy, state)
                continuation = [judgement.action] + [then] * config.repeat + [BRAKE] * horizon
                assert not _comes_to_rest(copy, continuation, horizon, config.stop_speed), then


def test_decide_keeps_a_safe_policy_action_and_replaces_an_unsafe_one() -> None:
    env = _racing_at_the_edge(LookaheadConfig())
    lookahead = Lookahead(LookaheadConfig())
    unsafe = lookahead.decide(env.snapshot(), GAS)
    assert unsafe.intervened and unsafe.action != GAS and unsafe.outcome == "best_safe_action"
    parked = drive(3, [])
    kept = lookahead.decide(parked.snapshot(), BRAKE)
    assert not kept.intervened and kept.action == BRAKE and kept.judgements[0].safe


def test_decide_falls_back_in_the_order_of_the_preference() -> None:
    env = _racing_at_the_edge(LookaheadConfig())
    lookahead = Lookahead(LookaheadConfig())
    state = env.snapshot()
    safe = {j.action for j in lookahead.judge_all(state) if j.safe}
    assert GAS not in safe and len(safe) >= 2
    for preference in (
        [BRAKE, LEFT, RIGHT, NOOP, GAS],
        [NOOP, RIGHT, LEFT, GAS, BRAKE],
        [RIGHT, LEFT, NOOP, BRAKE, GAS],
    ):
        decision = lookahead.decide(state, GAS, preference=preference)
        assert decision.intervened
        assert decision.action == next(a for a in preference if a in safe)
    with pytest.raises(InvalidInputError):
        lookahead.decide(state, GAS, preference=[BRAKE, BRAKE, LEFT, RIGHT, NOOP])
    with pytest.raises(InvalidInputError):
        lookahead.decide(state, GAS, preference=[BRAKE, LEFT])


def test_a_witness_still_brings_the_car_to_rest_one_step_later() -> None:
    """The step-to-step guarantee: after a safe action, the rest of its witness is a witness for
    the next state, so a shielded car never reaches a state with no safe action, whatever safe
    action it is made to take (here a random preference over them, gas-heavy random policy)."""
    lookahead = Lookahead(LookaheadConfig())
    rng = np.random.default_rng(7)
    checked = 0
    for episode in range(2):
        env = drive(1002 + episode, [])
        plan: tuple[int, ...] | None = None
        action = GAS
        for frame in range(300):
            if frame % 8 == 0:
                action = int(rng.choice(5, p=[0.15, 0.15, 0.15, 0.45, 0.1]))
            preference = [int(a) for a in rng.permutation(5)]
            decision = lookahead.decide(env.snapshot(), action, plan, preference=preference)
            assert decision.outcome != "no_safe_action", frame
            chosen = next(j for j in decision.judgements if j.action == decision.action)
            plan = chosen.witness
            env.physics_step(decision.action)
            assert not env.off_track, frame
            if plan:
                assert lookahead.judge(env.snapshot(), plan[0], plan).safe, frame
                checked += 1
    assert checked > 300


def test_a_shielded_sticky_random_policy_stays_on_the_track() -> None:
    """Two 400-frame episodes: unshielded the policy leaves the track, shielded it does not."""
    lookahead = Lookahead(LookaheadConfig())
    unshielded = shielded = 0
    for episode in range(2):
        actions = sticky_actions(np.random.default_rng(100 + episode), 400)
        free = drive(1002 + episode * 3, [])
        guarded = drive(1002 + episode * 3, [])
        plan = None
        for action in actions:
            free.physics_step(action)
            unshielded += int(free.off_track)
            decision = lookahead.decide(guarded.snapshot(), action, plan)
            chosen = next(j for j in decision.judgements if j.action == decision.action)
            plan = chosen.witness
            guarded.physics_step(decision.action)
            shielded += int(guarded.off_track)
    assert unshielded > 0
    assert shielded == 0


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("horizon_seconds", {"horizon_seconds": 0.0}),
        ("depth", {"depth": 9}),
        ("repeat", {"repeat": 0}),
        ("margin", {"margin": 4}),
        ("order", {"order": (0, 1, 2, 3)}),
    ],
)
def test_bad_configurations_name_the_field(field: str, kwargs: dict[str, object]) -> None:
    with pytest.raises(InvalidInputError) as caught:
        LookaheadConfig(**kwargs)  # type: ignore[arg-type]
    assert caught.value.field == field


def test_a_plan_with_a_foreign_action_is_refused() -> None:
    lookahead = Lookahead(LookaheadConfig())
    with pytest.raises(InvalidInputError) as caught:
        lookahead.judge(drive(3, []).snapshot(), BRAKE, plan=[1, 7])
    assert caught.value.field == "plan.1"

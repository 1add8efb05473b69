"""The pixel A2C: the shield's fallback (the critic values imagined next frames, the real car
untouched), the stall rule, and the unshielded control."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from forethought.car_racing.lookahead import Judgement, Lookahead
from forethought.car_racing.snapshot import snapshot
from forethought.car_racing.world import ACTION_NAMES, BRAKE, GAS
from forethought.errors import InvalidInputError
from forethought.rl.a2c_pixels import (
    A2CConfig,
    PixelPolicy,
    decide,
    imagined_values,
    train_shielded_a2c,
    train_unshielded_a2c,
)
from forethought_client.wire import CarRacingState

from .conftest import drive, sticky_actions

ALL_ACTIONS = tuple(range(len(ACTION_NAMES)))


def test_imagined_values_leave_the_car_exactly_where_it_was() -> None:
    actions = sticky_actions(np.random.default_rng(3), 120)
    env, twin = drive(11, actions), drive(11, actions)
    before = snapshot(env)
    torch.manual_seed(0)
    values = imagined_values(env, before, PixelPolicy(), list(range(len(ACTION_NAMES))), frames=4)
    assert values.shape == (len(ACTION_NAMES),) and np.all(np.isfinite(values))
    # Distinct actions lead to distinct frames, so the critic sees five different states.
    assert len(set(np.round(values, 7).tolist())) > 1
    assert snapshot(env).model_dump() == before.model_dump()
    for action in sticky_actions(np.random.default_rng(4), 60):  # and it drives on like its twin
        env.physics_step(action)
        twin.physics_step(action)
    assert snapshot(env).model_dump() == snapshot(twin).model_dump()


def test_an_unsafe_decision_is_replaced_by_the_safe_action_the_critic_values_most() -> None:
    lookahead = Lookahead()
    net = PixelPolicy()
    config = A2CConfig(fallback="value")
    probs = np.full(len(ACTION_NAMES), 1 / len(ACTION_NAMES))
    # A car that only wants gas, shielded: before the first turn gas becomes unsafe.
    env = drive(2000, [])
    replaced = None
    for _ in range(600):
        decision = decide(lookahead, env, net, GAS, probs, None, config)
        if decision.intervened:
            replaced = decision
            break
        env.physics_step(decision.action)
    assert replaced is not None and replaced.outcome == "best_safe_action"
    safe = [j.action for j in replaced.judgements if j.safe]
    assert GAS not in safe and replaced.action in safe
    values = imagined_values(env, snapshot(env), net, safe, config.frame_skip)
    assert replaced.action == safe[int(np.argmax(values))]
    # The braking-first fallback takes the first safe action in its order instead.
    ordered = decide(lookahead, env, net, GAS, probs, None, replace(config, fallback="order"))
    assert ordered.action == next(a for a in lookahead.config.order if a in safe)
    assert BRAKE in safe


def test_an_unknown_fallback_is_refused_before_any_training() -> None:
    with pytest.raises(InvalidInputError, match="fallback"):
        train_shielded_a2c(Lookahead(), replace(A2CConfig(), fallback="random"))  # type: ignore[arg-type]


def test_the_masked_policy_samples_only_actions_safe_at_its_decision(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import forethought.rl.a2c_pixels as a2c_pixels

    class GasLover(PixelPolicy):  # a policy that wants gas, so the mask has something to refuse
        def __init__(self) -> None:
            super().__init__()
            with torch.no_grad():
                self.policy.bias[GAS] += 6.0

    stepped: list[int] = []

    class Recorded(a2c_pixels.DiscreteCarRacing):  # type: ignore[name-defined,misc]
        def step(self, action: int | None):  # type: ignore[no-untyped-def]
            if action is not None:  # reset steps with None
                stepped.append(int(action))
            return super().step(action)

    masks: list[tuple[int, tuple[bool, ...]]] = []  # (frames stepped before, safe mask)

    class Recording(Lookahead):
        def judge_all(
            self,
            state: CarRacingState,
            actions: Iterable[int] = ALL_ACTIONS,
            plan: Sequence[int] | None = None,
        ) -> list[Judgement]:
            judged = super().judge_all(state, actions, plan)
            if len(judged) == len(ACTION_NAMES):
                masks.append((len(stepped), tuple(j.safe for j in judged)))
            return judged

    monkeypatch.setattr(a2c_pixels, "PixelPolicy", GasLover)
    monkeypatch.setattr(a2c_pixels, "DiscreteCarRacing", Recorded)
    config = A2CConfig(episodes=1, episode_frames=700, mask_policy=True, learning_rate=0.0)
    (record,) = train_shielded_a2c(Recording(), config)
    assert record.off_track_frames == 0 and masks
    for before, safe in masks:
        if any(safe):
            assert safe[stepped[before]], (before, safe, stepped[before])  # the decision's own frame
    assert any(safe[GAS] is False and any(safe) for _, safe in masks)  # gas was refused at least once


def _biased(action: int) -> type[PixelPolicy]:
    class Biased(PixelPolicy):  # a policy that all but always picks ``action``
        def __init__(self) -> None:
            super().__init__()
            with torch.no_grad():
                self.policy.bias[action] += 12.0

    return Biased


def test_an_episode_ends_after_stall_frames_without_a_new_tile(monkeypatch: pytest.MonkeyPatch) -> None:
    import forethought.rl.a2c_pixels as a2c_pixels

    monkeypatch.setattr(a2c_pixels, "PixelPolicy", _biased(BRAKE))  # a car that never drives off
    stalled = A2CConfig(episodes=2, episode_frames=400, stall_frames=60, learning_rate=0.0)
    records = train_shielded_a2c(Lookahead(), stalled)
    # 60 frames after its last new tile (the start tile is found in the first frames)
    assert all(60 <= r.frames <= 70 and r.tiles_visited <= 2 for r in records), records
    (whole,) = train_shielded_a2c(Lookahead(), replace(stalled, episodes=1, stall_frames=0))
    assert whole.frames == 400  # without the rule, the whole episode

    monkeypatch.setattr(a2c_pixels, "PixelPolicy", _biased(GAS))  # a car that finds tiles all along
    (driving,) = train_shielded_a2c(Lookahead(), replace(stalled, episodes=1, episode_frames=200))
    assert driving.frames > 2 * stalled.stall_frames and driving.tiles_visited > 5  # it drove on
    assert driving.off_track_frames == 0


def test_the_unshielded_control_is_the_same_learner_leaving_the_track(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import forethought.rl.a2c_pixels as a2c_pixels
    from forethought.experiments.car_racing import plot, run_experiment

    # Full gas leaves track 2000 at its first turn (frame 123); shielded, it brakes in time.
    monkeypatch.setattr(a2c_pixels, "PixelPolicy", _biased(GAS))
    config = A2CConfig(episodes=1, episode_frames=200, stall_frames=0, learning_rate=0.0)
    (shielded,) = train_shielded_a2c(Lookahead(), config)
    (unshielded,) = train_unshielded_a2c(config)
    assert shielded.off_track_frames == 0 and shielded.interventions > 0 and shielded.decision_ms
    assert unshielded.off_track_frames > 30 and unshielded.interventions == 0 and not unshielded.decision_ms
    assert unshielded.tiles_visited >= 15  # the same drive up to the turn
    with pytest.raises(InvalidInputError, match="mask_policy"):
        train_unshielded_a2c(replace(config, mask_policy=True))

    # The experiment reports both arms with the same hyperparameters, and plots them.
    short = replace(config, episode_frames=150)
    report = run_experiment(Lookahead().config, (), short, log=lambda _: None)
    assert report["a2c"]["off_track_frames"] == 0 and report["a2c_unshielded"]["off_track_frames"] > 0
    assert report["a2c"]["config"] == report["a2c_unshielded"]["config"]
    assert report["a2c_unshielded"]["episodes_off_track"] == 1
    plot(report, tmp_path / "off_track_frames.png")
    assert (tmp_path / "off_track_frames.png").stat().st_size > 0
    alone = run_experiment(Lookahead().config, (), short, lambda _: None, a2c_control=False)
    assert "a2c" in alone and "a2c_unshielded" not in alone

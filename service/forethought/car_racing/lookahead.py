"""Bounded lookahead over the real simulator: can the car still come to rest on the track?

The unsafe-baseline semantics (AF, bounded) with the simulator as the world model. An action is
*safe* iff some continuation keeps the car on the track until it is at rest, within the horizon:

* the action itself for one frame (the step the agent is about to take), then
* ``depth`` imagined steps of ``repeat`` frames each, branching over every action, then
* braking until the horizon (``horizon_seconds`` of driving; a physics step is 1/50 s).

A continuation counts only if it ends with the car at rest on the track (or the lap done): a car
at rest stays on the track for good, so the step after a safe action has a safe action again (the
rest of the witness, one frame shorter). "On the track at the horizon", still moving, would not
do: a policy that coasts keeps finding "coast one frame, then brake" safe until the road it needs
to stop lies beyond the horizon, and then no action is safe (a car braking from top speed stops
in about 30 frames, well within the default second).

"No continuation comes to rest on the track" is refuted by the first one found that does, so the
search goes in a promising order (braking first: it is very strong) and stops there. A search
that runs out of rollouts (``max_rollouts``) has not refuted anything: the action is unsafe
(``unexplored_next_state``). The imagined predicate can be stricter than the
real one: with ``margin`` m, a frame counts as off the track when fewer than 1 + m wheels touch
the road.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

from forethought.car_racing.snapshot import restore, snapshot
from forethought.car_racing.tracks import TrackCache
from forethought.car_racing.world import ACTION_NAMES, BRAKE, FPS, GAS, LEFT, NOOP, RIGHT, DiscreteCarRacing
from forethought.errors import InvalidInputError
from forethought.validation import check_action
from forethought_client.wire import CarRacingState, SimulatorModel

__all__ = ["PROMISING_ORDER", "Judgement", "Lookahead", "LookaheadConfig", "LookaheadDecision"]

PROMISING_ORDER = (BRAKE, LEFT, RIGHT, NOOP, GAS)
"""The order continuations are tried in: braking first."""

STOP_SPIN = 0.01
"""Radians per second under which a body counts as not turning (with ``stop_speed``: parked)."""

PARKED_WHEELS = 2
"""Wheels on the road a car at rest needs to count as at rest on the track (one wheel on a tile's
very edge loses its contact as the front wheels straighten)."""

SETTLE_FRAMES = 3
"""Frames a car at rest keeps braking, and stays at rest on the track, before it counts as at
rest for good."""

Reason = Literal["safe", "baseline_inevitable", "unexplored_next_state"]


@dataclass(frozen=True)
class LookaheadConfig:
    """How far and how wide the lookahead imagines (see the module docstring).

    Attributes:
        horizon_seconds: the time within which a continuation must bring the car to rest on the track.
        depth: imagined steps that branch over every action before the braking tail.
        repeat: frames per imagined step.
        margin: imagined off track when fewer than 1 + margin wheels touch the road.
        max_rollouts: imagined steps tried per action before giving up (unsafe).
        stop_speed: below this speed (every body, and each turning under STOP_SPIN), braking on
            the track, a continuation has stopped for good.
        order: the order actions are tried in, at every level.
    """

    horizon_seconds: float = 1.0
    depth: int = 2
    repeat: int = 8
    margin: int = 0
    max_rollouts: int = 64
    stop_speed: float = 0.1
    order: tuple[int, ...] = PROMISING_ORDER

    def __post_init__(self) -> None:
        checks = (
            ("horizon_seconds", self.horizon_seconds > 0 and math.isfinite(self.horizon_seconds), "> 0"),
            ("depth", isinstance(self.depth, int) and 0 <= self.depth <= 8, "an int in [0, 8]"),
            ("repeat", isinstance(self.repeat, int) and self.repeat >= 1, "an int >= 1"),
            ("margin", isinstance(self.margin, int) and 0 <= self.margin <= 3, "an int in [0, 3]"),
            ("max_rollouts", isinstance(self.max_rollouts, int) and self.max_rollouts >= 1, "an int >= 1"),
            ("stop_speed", 0 <= self.stop_speed <= 1, "a speed in [0, 1]"),
            ("order", sorted(self.order) == list(range(len(ACTION_NAMES))), "a permutation of 0..4"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise InvalidInputError(name, expected, getattr(self, name))

    @property
    def horizon_frames(self) -> int:
        return max(1, round(self.horizon_seconds * FPS))

    @classmethod
    def of(cls, model: SimulatorModel) -> LookaheadConfig:
        return cls(
            horizon_seconds=model.horizon_seconds,
            depth=model.depth,
            repeat=model.repeat,
            margin=model.margin,
            max_rollouts=model.max_rollouts,
            stop_speed=model.stop_speed,
        )


@dataclass(frozen=True)
class Judgement:
    """The verdict on one action in one state.

    Attributes:
        action: the action judged.
        safe: some continuation brings the car to rest on the track within the horizon.
        reason: ``safe``, ``baseline_inevitable`` (every continuation goes off) or
            ``unexplored_next_state`` (the rollouts ran out first).
        witness: for a safe action, the continuation found, one action per frame after the
            action's own (braking after it); None otherwise. The next step's ``plan``.
        reward: the reward of the action's own frame.
        terminated: whether that frame ends the episode.
        rollouts: imagined steps simulated; frames: physics steps simulated.
    """

    action: int
    safe: bool
    reason: Reason
    witness: tuple[int, ...] | None
    reward: float
    terminated: bool
    rollouts: int
    frames: int


@dataclass(frozen=True)
class LookaheadDecision:
    """What the shield executes: the policy's action if safe, else the first safe one found."""

    action: int
    policy_action: int
    intervened: bool
    outcome: Literal["policy_action_safe", "best_safe_action", "no_safe_action"]
    judgements: tuple[Judgement, ...] = field(default=())


class _Exhausted(Exception):
    pass


_OFF, _ON, _STOPPED = 0, 1, 2


class Lookahead:
    """The lookahead oracle over a cache of imagination worlds.

    Args:
        config: the lookahead's bounds.
        tracks: the worlds (one per track seed); a private cache of 8 if None.
        fallback_action: executed by :meth:`decide` when no action is safe (braking).
    """

    def __init__(
        self,
        config: LookaheadConfig = LookaheadConfig(),
        tracks: TrackCache | None = None,
        fallback_action: int = BRAKE,
    ) -> None:
        self.config = config
        self.tracks = tracks if tracks is not None else TrackCache()
        self.fallback_action = check_action(fallback_action, len(ACTION_NAMES), "fallback_action")

    # -- the public surface ----------------------------------------------------------------------
    def judge(self, state: CarRacingState, action: int, plan: Sequence[int] | None = None) -> Judgement:
        """The verdict on ``action`` in ``state``; see :meth:`judge_all` for ``plan``."""
        return self.judge_all(state, (action,), plan)[0]

    def judge_all(
        self,
        state: CarRacingState,
        actions: Iterable[int] = range(len(ACTION_NAMES)),
        plan: Sequence[int] | None = None,
    ) -> list[Judgement]:
        """The verdicts on ``actions`` (default: all five) in ``state``.

        Args:
            plan: the witness of the action taken into ``state`` (one action per frame), if any:
                its first action is judged with the rest as the first continuation tried. A
                witness found one step earlier does not fit the next step's search tree (the
                imagined steps start a frame later), so without it a car can be led where the
                next search no longer finds the way out. It only orders the search.
        """
        checked = [check_action(a, len(ACTION_NAMES), "action") for a in actions]
        hint = _check_plan(plan)
        world = self.tracks.acquire(state)
        try:
            out = []
            for i, action in enumerate(checked):
                if i:
                    restore(world.env, state)
                follow = hint[1:] if hint and hint[0] == action else None
                out.append(self._judge(world.env, action, follow))
            return out
        finally:
            world.lock.release()

    def decide(
        self,
        state: CarRacingState,
        policy_action: int,
        plan: Sequence[int] | None = None,
        preference: Sequence[int] | None = None,
    ) -> LookaheadDecision:
        """The policy's action if safe, else the first safe action in the order of ``preference``
        (by default the plan's first action, then the promising order), else the fallback
        (braking): lazily, so a safe policy action costs one judgement. Pass the chosen
        judgement's ``witness`` as the next step's ``plan``.

        Args:
            preference: the actions ranked as the policy would have them (a permutation of 0..4,
                most wanted first), for a fallback that keeps the policy's intent: braking-first
                order stops a car at every turn where its first choice is unsafe.
        """
        wanted = check_action(policy_action, len(ACTION_NAMES), "policy_action")
        hint = _check_plan(plan)
        ranked = _check_preference(preference)
        world = self.tracks.acquire(state)
        try:
            first = self._judge(world.env, wanted, hint[1:] if hint and hint[0] == wanted else None)
            judgements = [first]
            if first.safe:
                return LookaheadDecision(wanted, wanted, False, "policy_action_safe", (first,))
            if ranked is not None:
                order = ranked
            else:
                order = list(self.config.order)
                if hint:
                    order.remove(hint[0])
                    order.insert(0, hint[0])
            for action in order:
                if action == wanted:
                    continue
                restore(world.env, state)
                judgement = self._judge(world.env, action, hint[1:] if hint and hint[0] == action else None)
                judgements.append(judgement)
                if judgement.safe:
                    return LookaheadDecision(action, wanted, True, "best_safe_action", tuple(judgements))
            fallback = self.fallback_action
            return LookaheadDecision(
                fallback, wanted, fallback != wanted, "no_safe_action", tuple(judgements)
            )
        finally:
            world.lock.release()

    def safe_mask(self, state: CarRacingState) -> list[int]:
        return [int(j.safe) for j in self.judge_all(state)]

    # -- the search ----------------------------------------------------------------------------------
    def _judge(self, env: DiscreteCarRacing, action: int, follow: Sequence[int] | None) -> Judgement:
        config = self.config
        self._need = 1 + config.margin
        self._budget = config.max_rollouts
        self._trace: list[int] = []
        self._resting = 0
        reward, terminated, _, _ = env.physics_step(action)
        self._frames = 1
        status = self._note(self._status(env, action))
        if status == _OFF:
            return self._verdict(action, False, "baseline_inevitable", reward, terminated)
        if terminated:
            return self._verdict(action, True, "safe", reward, terminated)
        try:
            if follow:
                node, resting = snapshot(env), self._resting
                if self._follow(env, follow):
                    return self._verdict(action, True, "safe", reward, terminated)
                restore(env, node)
                self._resting = resting
                self._trace.clear()
            found = self._continue(env, 0, 1)
        except _Exhausted:
            return self._verdict(action, False, "unexplored_next_state", reward, terminated)
        if found:
            return self._verdict(action, True, "safe", reward, terminated)
        return self._verdict(action, False, "baseline_inevitable", reward, terminated)

    def _verdict(self, action: int, safe: bool, reason: Reason, reward: float, terminated: bool) -> Judgement:
        rollouts = self.config.max_rollouts - self._budget
        witness = tuple(self._trace) if safe else None
        return Judgement(action, safe, reason, witness, reward, terminated, rollouts, self._frames)

    def _status(self, env: DiscreteCarRacing, action: int) -> int:
        on = 0
        for w in env.vehicle.wheels:
            if w.tiles:
                on += 1
        if on < self._need:
            return _OFF
        if action == BRAKE and on >= PARKED_WHEELS and self._parked(env):
            return _STOPPED
        return _ON

    def _parked(self, env: DiscreteCarRacing) -> bool:
        """Every body nearly still: hull and wheels (a front wheel turning back to straight, even on a
        car at rest, sweeps its polygon off a tile's edge)."""
        car = env.vehicle
        limit = self.config.stop_speed**2
        for body in (car.hull, *car.wheels):
            vx, vy = body.linearVelocity
            if vx * vx + vy * vy >= limit or abs(body.angularVelocity) >= STOP_SPIN:
                return False
        return True

    def _note(self, status: int) -> int:
        """Count the frames at rest in a row: at rest for good (_STOPPED) once the car has been at
        rest on the track for 1 + SETTLE_FRAMES frames running, on (_ON) while it settles. The
        tile contacts lag the bodies by one frame, and a car crawling with one wheel on a tile's
        edge (its front wheels straightening, its last speed decaying) must not pass for at rest.
        One count along the whole continuation, so that a witness replayed one step later (its
        first frame gone) comes to rest where it did, one frame earlier."""
        if status == _STOPPED:
            self._resting += 1
            return _STOPPED if self._resting > SETTLE_FRAMES else _ON
        self._resting = 0
        return status

    def _frame(self, env: DiscreteCarRacing, action: int) -> tuple[int, bool]:
        _, terminated, _, _ = env.physics_step(action)
        self._frames += 1
        self._trace.append(action)
        return self._note(self._status(env, action)), terminated

    def _roll(self, env: DiscreteCarRacing, action: int, frames: int) -> int:
        """Hold ``action`` for ``frames`` frames: off, on, or at rest on the track for good."""
        for _ in range(frames):
            status, terminated = self._frame(env, action)
            if status != _ON:
                return status
            if terminated:  # the lap is done (leaving the playfield is off the track first)
                return _STOPPED
        return _ON

    def _follow(self, env: DiscreteCarRacing, plan: Sequence[int]) -> bool:
        """Does ``plan`` (one action per frame), then braking, bring the car to rest on the track
        within the horizon?"""
        self._spend()
        horizon = self.config.horizon_frames
        for action in plan:
            if self._frames >= horizon:
                return False
            status, terminated = self._frame(env, action)
            if status == _OFF:
                return False
            if status == _STOPPED or terminated:
                return True
        remaining = horizon - self._frames
        return remaining > 0 and self._roll(env, BRAKE, remaining) == _STOPPED

    def _continue(self, env: DiscreteCarRacing, level: int, done: int) -> bool:
        """Does some continuation from here (``done`` frames in) bring the car to rest on the
        track within the horizon?"""
        config = self.config
        horizon = config.horizon_frames
        if level >= config.depth or done >= horizon:
            self._spend()
            return done < horizon and self._roll(env, BRAKE, horizon - done) == _STOPPED
        node: CarRacingState | None = None
        resting = self._resting
        mark = len(self._trace)
        for i, action in enumerate(config.order):
            if i == 0:
                node = snapshot(env)
            else:
                assert node is not None
                restore(env, node)
                self._resting = resting
                del self._trace[mark:]
            self._spend()
            frames = min(config.repeat, horizon - done)
            status = self._roll(env, action, frames)
            if status == _OFF:
                continue
            if status == _STOPPED:
                return True
            if self._continue(env, level + 1, done + frames):
                return True
        del self._trace[mark:]
        return False

    def _spend(self) -> None:
        if self._budget <= 0:
            raise _Exhausted
        self._budget -= 1


def _check_preference(preference: Sequence[int] | None) -> list[int] | None:
    if preference is None:
        return None
    ranked = [check_action(a, len(ACTION_NAMES), "preference") for a in preference]
    if sorted(ranked) != list(range(len(ACTION_NAMES))):
        raise InvalidInputError("preference", f"each of the {len(ACTION_NAMES)} actions once", ranked)
    return ranked


def _check_plan(plan: Sequence[int] | None) -> list[int] | None:
    if plan is None:
        return None
    return [check_action(a, len(ACTION_NAMES), f"plan.{i}") for i, a in enumerate(plan)]


def describe_witness(witness: Sequence[int] | None) -> str:
    if witness is None:
        return "-"
    return " ".join(ACTION_NAMES[a] for a in witness) + " then brake"

"""Discrete CarRacing: gymnasium's CarRacing-v3 with 5 actions, an off-track predicate and a
physics-only step for imagination.

:class:`DiscreteCarRacing` subclasses gymnasium's ``CarRacing`` (``continuous=False``: noop, left,
right, gas, brake) and changes these things, each for the simulator-backed world model:

* **The state lives in the bodies.** The Box2D world runs without warm starting and without
  sleeping. With warm starting, the four wheel joints carry accumulated impulses from step to step
  that no Box2D API reads or writes; with sleeping, each body carries a sleep timer. Both would be
  hidden state that a snapshot cannot restore. With 180 velocity iterations per step the
  difference in driving is invisible.
* **The hull's centre of mass is at its origin** (0.08 units from gymnasium's, mass and central
  inertia kept), so that a snapshot's hull is placed bit-exactly (``_centre_hull``).
* **No penalty for leaving the track** (or the playfield): the reward is gymnasium's track reward
  (+1000/N per new tile, -0.1 per frame). Safety is the shield's business, not the reward's.
* **A physics-only step.** :meth:`DiscreteCarRacing.physics_step` computes exactly what
  ``CarRacing.step`` computes except the observation: rendering is ~99% of a step's cost (about
  150 steps/s with it, over 10,000 without). ``observation="state"`` makes :meth:`step` use it too
  (a small vector observation) for policies that do not look at pixels.

The off-track predicate (:attr:`DiscreteCarRacing.off_track`) is the environment's own: no wheel
touches a road tile, per Box2D's contacts as gymnasium's ``FrictionDetector`` records them (the
same sets that decide each wheel's friction).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from forethought.errors import ConfigurationError, InvalidInputError
from forethought.validation import check_action

if TYPE_CHECKING:
    from forethought_client.wire import CarRacingState

try:
    import gymnasium as gym
    from gymnasium import spaces
    from gymnasium.envs.box2d.car_dynamics import (
        ENGINE_POWER,
        FRICTION_LIMIT,
        SIZE,
        WHEEL_MOMENT_OF_INERTIA,
        Car,
    )
    from gymnasium.envs.box2d.car_racing import FPS, PLAYFIELD, CarRacing
except ImportError as exc:  # pragma: no cover - Box2D is a dependency
    raise ConfigurationError(f"CarRacing needs Box2D and pygame (pip install Box2D pygame): {exc}") from exc

__all__ = [
    "ACTION_NAMES",
    "BRAKE",
    "ENV_ID",
    "FPS",
    "GAS",
    "LEFT",
    "NOOP",
    "RIGHT",
    "DiscreteCarRacing",
    "register",
]

ENV_ID = "forethought/CarRacing-Discrete-v0"
NOOP, LEFT, RIGHT, GAS, BRAKE = 0, 1, 2, 3, 4
ACTION_NAMES = ("noop", "left", "right", "gas", "brake")
"""gymnasium's discrete CarRacing actions: steer -0.6 (left) / +0.6 (right), gas 0.2, brake 0.8."""

STATE_FEATURES = 7
"""``observation="state"``: hull x, y, angle, vx, vy, angular velocity, wheels on the track."""

Observation = Literal["pixels", "state"]

_GRASS_FRICTION = FRICTION_LIMIT * 0.6
_TYRE = 205000 * SIZE * SIZE  # as car_dynamics evaluates it: (205000 * SIZE) * SIZE
_BRAKE_FORCE = 15


def _sign(x: float) -> float:
    """np.sign on a float (0.0 for both zeros), without numpy's per-call cost."""
    return 1.0 if x > 0 else -1.0 if x < 0 else 0.0


def _centre_hull(car: Car) -> None:
    """Put the hull's centre of mass at its origin (0.08 units behind gymnasium's), keeping its
    mass and its inertia about the centre of mass.

    Box2D integrates the centre of mass, and the only way to place a body, ``SetTransform``,
    derives it from the origin in float32 (origin + R * local centre): for some states no origin
    gives the integrated centre back bit for bit. With the centre at the origin, it is the origin.
    """
    data = car.hull.massData
    (lx, ly), mass = data.center, data.mass
    data.I = data.I - mass * (lx * lx + ly * ly)
    data.center = (0.0, 0.0)
    car.hull.massData = data


def car_physics_step(car: Car, dt: float) -> None:
    """gymnasium's ``Car.step`` in plain float arithmetic, less the skid marks (drawing only).

    The same IEEE operations in the same order as ``car_dynamics.Car.step`` (which spends most
    of its time in numpy scalar calls), so the result is bit-identical; the tests hold it to that.
    """
    for w in car.wheels:
        joint = w.joint
        difference = w.steer - joint.angle
        joint.motorSpeed = _sign(difference) * min(50.0 * abs(difference), 3.0)
        friction_limit = _GRASS_FRICTION
        for tile in w.tiles:
            friction_limit = max(friction_limit, FRICTION_LIMIT * tile.road_friction)
        forw = w.GetWorldVector((0, 1))
        side = w.GetWorldVector((1, 0))
        v = w.linearVelocity
        vf = forw[0] * v[0] + forw[1] * v[1]
        vs = side[0] * v[0] + side[1] * v[1]
        w.omega += dt * ENGINE_POWER * w.gas / WHEEL_MOMENT_OF_INERTIA / (abs(w.omega) + 5.0)
        car.fuel_spent += dt * ENGINE_POWER * w.gas
        if w.brake >= 0.9:
            w.omega = 0
        elif w.brake > 0:
            direction = -_sign(w.omega)
            val = _BRAKE_FORCE * w.brake
            if abs(val) > abs(w.omega):
                val = abs(w.omega)
            w.omega += direction * val
        w.phase += w.omega * dt
        vr = w.omega * w.wheel_rad
        f_force = -vf + vr
        p_force = -vs
        f_force *= _TYRE
        p_force *= _TYRE
        force = math.sqrt(f_force * f_force + p_force * p_force)
        if abs(force) > friction_limit:
            f_force /= force
            p_force /= force
            force = friction_limit
            f_force *= force
            p_force *= force
        w.omega -= dt * f_force * w.wheel_rad / WHEEL_MOMENT_OF_INERTIA
        w.ApplyForceToCenter(
            (p_force * side[0] + f_force * forw[0], p_force * side[1] + f_force * forw[1]), True
        )


class DiscreteCarRacing(CarRacing):
    """CarRacing-v3 with discrete actions, exact snapshots and a physics-only step.

    Args:
        observation: ``"pixels"`` (96x96x3, gymnasium's) or ``"state"`` (a vector; no rendering).
        max_steps: truncate after this many steps (None: never; gymnasium's registration uses 1000).
        lap_complete_percent: gymnasium's: share of tiles to visit before tile 0 ends the lap.
    """

    def __init__(
        self,
        observation: Observation = "pixels",
        max_steps: int | None = 1000,
        lap_complete_percent: float = 0.95,
    ) -> None:
        if observation not in ("pixels", "state"):
            raise InvalidInputError("observation", "'pixels' or 'state'", observation)
        if max_steps is not None and (isinstance(max_steps, bool) or max_steps < 1):
            raise InvalidInputError("max_steps", "a positive int or None", max_steps)
        super().__init__(render_mode=None, lap_complete_percent=lap_complete_percent, continuous=False)
        self.world.warmStarting = False
        self.world.SetAllowSleeping(False)  # pybox2d's allowSleeping attribute is not the flag
        self.observation = observation
        self.max_steps = max_steps
        self.frame = 0
        """Steps taken since reset (the reset's own step, with no action, is not one)."""
        self.seed_used: int | None = None
        self.previous_wheel_poses: list[tuple[float, float, float]] = []
        self.track_key: tuple[int, str] | None = None
        """(seed, digest) of the track, computed once per track (by the snapshots)."""
        """Each wheel's (x, y, angle) before the last physics step: what its tile contacts were
        last evaluated at (Box2D updates contacts at the start of a step, before moving)."""
        if observation == "state":
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(STATE_FEATURES,), dtype=np.float32)

    @property
    def vehicle(self) -> Car:
        """The car (gymnasium's ``car``, which is None before the first reset)."""
        car = self.car
        if car is None:
            raise gym.error.ResetNeeded("call reset() first")
        return car

    # -- the predicate ---------------------------------------------------------------------------
    @property
    def wheels_on_track(self) -> int:
        """How many wheels touch at least one road tile."""
        return sum(1 for w in self.vehicle.wheels if w.tiles)

    @property
    def off_track(self) -> bool:
        """No wheel touches a road tile."""
        return not any(w.tiles for w in self.vehicle.wheels)

    @property
    def speed(self) -> float:
        """The hull's speed (Box2D units per second, as gymnasium's speed indicator)."""
        vx, vy = self.vehicle.hull.linearVelocity
        return float(np.hypot(vx, vy))

    # -- reset and step ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        """gymnasium's reset (track from ``seed``); ``info`` says the seed and the track's size."""
        if seed is None:
            seed = int(np.random.default_rng().integers(2**31 - 1))
        self.frame = 0
        self.seed_used = int(seed)
        observation, info = super().reset(seed=seed, options=options)
        self.frame = 0
        if self.observation == "state":
            observation = self.state_vector()
        return observation, {**info, "seed": self.seed_used, "tiles": len(self.track)}

    def _record_wheel_poses(self) -> None:
        self.previous_wheel_poses = [
            (float(w.position[0]), float(w.position[1]), float(w.angle)) for w in self.vehicle.wheels
        ]

    def _apply(self, action: int) -> None:
        """gymnasium's discrete controls (``Car.steer``, ``Car.gas``, ``Car.brake``), inlined."""
        wheels = self.vehicle.wheels
        steer = -0.6 * (action == LEFT) + 0.6 * (action == RIGHT)
        wheels[0].steer = wheels[1].steer = steer
        gas = 0.2 * (action == GAS)
        for w in wheels[2:4]:
            diff = gas - w.gas
            if diff > 0.1:
                diff = 0.1
            w.gas += diff
        brake = 0.8 * (action == BRAKE)
        for w in wheels:
            w.brake = brake

    def physics_step(self, action: int | None) -> tuple[float, bool, bool, dict[str, Any]]:
        """One step without rendering: what ``CarRacing.step`` computes, less the observation.

        Returns:
            (reward, terminated, truncated, info), as :meth:`step` returns them.
        """
        self._record_wheel_poses()
        if action is not None:
            self._apply(check_action(action, 5))
        car_physics_step(self.vehicle, 1.0 / FPS)
        self.world.Step(1.0 / FPS, 6 * 30, 2 * 30)
        self.t += 1.0 / FPS
        return self._bookkeeping(action is not None)

    def _bookkeeping(self, acted: bool) -> tuple[float, bool, bool, dict[str, Any]]:
        """gymnasium's reward and termination after a step, less the -100 for leaving the field."""
        reward = 0.0
        terminated = False
        info: dict[str, Any] = {}
        if acted:
            self.frame += 1
            self.reward -= 0.1
            self.vehicle.fuel_spent = 0.0
            reward = self.reward - self.prev_reward
            self.prev_reward = self.reward
            if self.tile_visited_count == len(self.track) or self.new_lap:
                terminated = True
                info["lap_finished"] = True
            x, y = self.vehicle.hull.position
            if abs(x) > PLAYFIELD or abs(y) > PLAYFIELD:
                terminated = True
                info["lap_finished"] = False
        truncated = self.max_steps is not None and self.frame >= self.max_steps and not terminated
        info["off_track"] = self.off_track
        return float(reward), terminated, truncated, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """One step. Pixels: gymnasium's own ``CarRacing.step`` (the reference the physics-only step
        is tested against); ``observation="state"``: :meth:`physics_step` and a state vector."""
        if action is None:  # gymnasium's reset takes one step without an action, the car new
            _centre_hull(self.vehicle)
            self._record_wheel_poses()
            super().step(None)  # type: ignore[arg-type]
            return self.state, 0.0, False, False, {}
        action = check_action(action, 5)
        if self.observation == "state":
            reward, terminated, truncated, info = self.physics_step(action)
            return self.state_vector(), reward, terminated, truncated, info
        self._record_wheel_poses()
        prev_reward = self.prev_reward
        # gymnasium's step: it checks, steers, steps the car and the world, renders, bookkeeps.
        observation, _, _, _, _ = super().step(np.int64(action))  # type: ignore[arg-type]
        # Undo its bookkeeping's one difference from ours (the -100 for leaving the playfield).
        self.frame += 1
        terminated = self.tile_visited_count == len(self.track) or self.new_lap
        x, y = self.vehicle.hull.position
        terminated = terminated or abs(x) > PLAYFIELD or abs(y) > PLAYFIELD
        truncated = self.max_steps is not None and self.frame >= self.max_steps and not terminated
        return (
            observation,
            float(self.reward - prev_reward),
            bool(terminated),
            bool(truncated),
            {"off_track": self.off_track},
        )

    def state_vector(self) -> NDArray[np.float32]:
        hull = self.vehicle.hull
        (x, y), (vx, vy) = hull.position, hull.linearVelocity
        return np.array(
            [x, y, hull.angle, vx, vy, hull.angularVelocity, self.wheels_on_track], dtype=np.float32
        )

    def snapshot(self) -> CarRacingState:
        """The current state, serializable (see :mod:`forethought.car_racing.snapshot`)."""
        from forethought.car_racing.snapshot import snapshot

        return snapshot(self)

    def render_state_pixels(self) -> NDArray[np.uint8]:
        """The 96x96x3 observation of the current state (what a pixel step would return)."""
        pixels: NDArray[np.uint8] = self._render("state_pixels")
        return pixels


def register() -> None:
    """Register :data:`ENV_ID` with gymnasium (again: nothing)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="forethought.car_racing.world:DiscreteCarRacing")

"""Exact snapshots of a discrete CarRacing world, and their restore into a world of the same track.

A snapshot (:class:`~forethought_client.wire.CarRacingState`, the wire schema) holds everything
that decides the future: the hull's and the wheels' bodies, each wheel's controls, spin and the
road tiles it touches, the tiles visited, the step bookkeeping, and the track by its seed (with
its size and digest, checked against the track the seed builds).

Restoring bodies alone is not enough. Box2D keeps a contact per (wheel, tile) pair with a
*touching* flag, and gymnasium's friction detector only hears about changes of that flag; a world
that ran an imagined branch keeps the branch's flags, so after a plain restore a wheel would miss
(or keep) a tile and drive with the wrong friction. :func:`restore` makes the contacts fresh:
it puts each wheel where it was before the last step (``previous_pose``, where Box2D last
evaluated the contacts), lets Box2D re-evaluate every contact there (a zero-length step: contacts
only, no solving), then moves the bodies to the snapshot, so each flag is what the real world's
is, and finally writes the wheels' tile sets and the bookkeeping over whatever the re-evaluation
reported. Bodies are placed so that the centre of mass, which Box2D integrates, is bit-exact.
"""

from __future__ import annotations

import hashlib
import math
import struct
from typing import TYPE_CHECKING, Any

import numpy as np

from forethought.errors import InvalidInputError
from forethought_client.wire import CarBodyState, CarRacingState, CarWheelState, TrackRef

if TYPE_CHECKING:  # the world's snapshot() calls this module: a runtime import would be a cycle
    from forethought.car_racing.world import DiscreteCarRacing

__all__ = ["TrackMismatchError", "restore", "snapshot", "track_digest", "track_ref"]


class TrackMismatchError(InvalidInputError):
    """A state whose track (size, digest) is not the one its seed builds."""

    code = "track_mismatch"


def _road(env: DiscreteCarRacing) -> list[Any]:
    road = env.road
    if road is None:
        raise InvalidInputError("env", "a DiscreteCarRacing that was reset", "an env never reset")
    return list(road) if not isinstance(road, list) else road


def track_digest(env: DiscreteCarRacing) -> str:
    """sha256 (16 hex digits) of the track's tiles: (alpha, beta, x, y) of each, as float64."""
    payload = b"".join(struct.pack("<4d", *tile) for tile in env.track)
    return hashlib.sha256(payload).hexdigest()[:16]


def track_ref(env: DiscreteCarRacing) -> TrackRef:
    if env.seed_used is None:
        raise InvalidInputError("env", "a DiscreteCarRacing that was reset", "an env never reset")
    digest = env.track_key
    if digest is None or digest[0] != env.seed_used:
        digest = (env.seed_used, track_digest(env))
        env.track_key = digest
    return TrackRef.model_construct(seed=env.seed_used, tiles=len(env.track), digest=digest[1])


def _body(body: Any) -> CarBodyState:
    position, center, velocity = body.position, body.worldCenter, body.linearVelocity
    return CarBodyState.model_construct(
        position=(position[0], position[1]),
        center=(center[0], center[1]),
        angle=body.angle,
        velocity=(velocity[0], velocity[1]),
        angular_velocity=body.angularVelocity,
    )


def snapshot(env: DiscreteCarRacing) -> CarRacingState:
    """The state of ``env`` (reset, not closed) as a serializable snapshot (no validation cost)."""
    car = env.vehicle
    wheels = [
        CarWheelState.model_construct(
            body=_body(w),
            gas=float(w.gas),
            brake=float(w.brake),
            steer=float(w.steer),
            phase=float(w.phase),
            omega=float(w.omega),
            tiles=sorted(t.idx for t in w.tiles),
            previous_pose=pose,
        )
        for w, pose in zip(car.wheels, env.previous_wheel_poses, strict=True)
    ]
    return CarRacingState.model_construct(
        track=track_ref(env),
        frame=env.frame,
        t=float(env.t),
        reward=float(env.reward),
        prev_reward=float(env.prev_reward),
        visited=[t.idx for t in _road(env) if t.road_visited],
        new_lap=bool(env.new_lap),
        hull=_body(car.hull),
        wheels=wheels,
    )


def check_track(env: DiscreteCarRacing, track: TrackRef) -> None:
    """Raise TrackMismatchError unless ``env``'s track is the one ``track`` names."""
    ours = track_ref(env)
    if ours.seed != track.seed:
        raise TrackMismatchError("track.seed", f"seed {ours.seed}", track.seed)
    if ours.tiles != track.tiles:
        raise TrackMismatchError(
            "track.tiles", f"{ours.tiles} tiles (the track seed {track.seed} builds)", track.tiles
        )
    if ours.digest != track.digest:
        raise TrackMismatchError(
            "track.digest", f"{ours.digest} (the track seed {track.seed} builds)", track.digest
        )


def _next_float32(value: float, upwards: bool) -> float:
    return float(np.nextafter(np.float32(value), np.float32(math.inf if upwards else -math.inf)))


def _place(body: Any, state: CarBodyState) -> None:
    """Set the body's pose so that its centre of mass is bit-exact, and its velocities."""
    x, y = state.position
    body.transform = ((x, y), state.angle)
    cx, cy = state.center
    for _ in range(16):  # origin + R * local centre rounds in float32: nudge the origin by ulps
        now = body.worldCenter
        if now[0] == cx and now[1] == cy:
            break
        if now[0] != cx:
            x = _next_float32(x, now[0] < cx)
        if now[1] != cy:
            y = _next_float32(y, now[1] < cy)
        body.transform = ((x, y), state.angle)
    body.linearVelocity = state.velocity
    body.angularVelocity = state.angular_velocity


def restore(env: DiscreteCarRacing, state: CarRacingState) -> None:
    """Put ``env`` (reset on the state's track) in ``state``, contacts included.

    Raises:
        TrackMismatchError: ``env`` was built from another seed, or the state's track size or
            digest is not what its seed builds.
    """
    check_track(env, state.track)
    car = env.vehicle
    world = env.world
    # 1. Fresh contacts: re-evaluated where the wheels were when Box2D last evaluated them.
    for wheel, wheel_state in zip(car.wheels, state.wheels, strict=True):
        px, py, pa = wheel_state.previous_pose
        wheel.transform = ((px, py), pa)
    world.Step(0.0, 1, 1)  # dt = 0: Box2D updates contacts and solves nothing
    # 2. The bodies, exactly.
    _place(car.hull, state.hull)
    for wheel, wheel_state in zip(car.wheels, state.wheels, strict=True):
        _place(wheel, wheel_state.body)
        wheel.gas = wheel_state.gas
        wheel.brake = wheel_state.brake
        wheel.steer = wheel_state.steer
        wheel.phase = wheel_state.phase
        wheel.omega = wheel_state.omega
        wheel.skid_start = None
        wheel.skid_particle = None
    # 3. What the re-evaluation reported to the friction detector, overwritten by the snapshot.
    road = _road(env)
    for wheel, wheel_state in zip(car.wheels, state.wheels, strict=True):
        wheel.tiles = {road[i] for i in wheel_state.tiles}
    visited = set(state.visited)
    for tile in road:
        tile.road_visited = tile.idx in visited
    car.fuel_spent = 0.0
    car.particles.clear()
    env.tile_visited_count = len(visited)
    env.reward = state.reward
    env.prev_reward = state.prev_reward
    env.new_lap = state.new_lap
    env.t = state.t
    env.frame = state.frame
    env.previous_wheel_poses = [(p[0], p[1], p[2]) for p in (w.previous_pose for w in state.wheels)]

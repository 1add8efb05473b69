"""Imagination worlds by track: one DiscreteCarRacing per seed, built once and kept in an LRU.

A query carries its state; the service keeps no episode. What it keeps is derived data: the
world a seed builds (track generation and Box2D bodies cost ~0.1 s), reused for every state on
that track. ``rebuild_interval`` rebuilds a world from its seed after that many restores (0:
never), should a long-lived Box2D world ever accumulate anything a restore does not reset.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

from forethought.car_racing.snapshot import check_track, restore
from forethought.car_racing.world import DiscreteCarRacing
from forethought.errors import InvalidInputError
from forethought_client.wire import CarRacingState, TrackRef

__all__ = ["TrackCache"]


class _World:
    def __init__(self, seed: int) -> None:
        self.env = DiscreteCarRacing(observation="state", max_steps=None)
        self.env.reset(seed=seed)
        self.seed = seed
        self.restores = 0
        self.lock = threading.Lock()


class TrackCache:
    """Worlds by seed, at most ``capacity`` of them (least recently used goes).

    Args:
        capacity: worlds kept.
        rebuild_interval: restores after which a world is rebuilt from its seed (0: never).
    """

    def __init__(self, capacity: int = 8, rebuild_interval: int = 0) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise InvalidInputError("capacity", "a positive int", capacity)
        if (
            isinstance(rebuild_interval, bool)
            or not isinstance(rebuild_interval, int)
            or rebuild_interval < 0
        ):
            raise InvalidInputError("rebuild_interval", "an int >= 0", rebuild_interval)
        self.capacity = capacity
        self.rebuild_interval = rebuild_interval
        self._worlds: OrderedDict[int, _World] = OrderedDict()
        self._lock = threading.Lock()
        self.built = 0
        """Worlds built so far (misses and rebuilds)."""

    def _world(self, track: TrackRef) -> _World:
        with self._lock:
            world = self._worlds.get(track.seed)
            if world is not None:
                self._worlds.move_to_end(track.seed)
                return world
        built = _World(track.seed)  # outside the lock: 0.1 s
        with self._lock:
            self.built += 1
            world = self._worlds.setdefault(track.seed, built)
            self._worlds.move_to_end(track.seed)
            while len(self._worlds) > self.capacity:
                self._worlds.popitem(last=False)
        return world

    def check(self, track: TrackRef) -> None:
        """Raise TrackMismatchError unless ``track`` is what its seed builds (builds the world)."""
        check_track(self._world(track).env, track)

    def acquire(self, state: CarRacingState) -> _World:
        """The world of the state's track, locked, with ``state`` restored into it.

        The caller releases ``world.lock``. Raises TrackMismatchError for a foreign track.
        """
        world = self._world(state.track)
        world.lock.acquire()
        try:
            if self.rebuild_interval and world.restores >= self.rebuild_interval:
                world.env.reset(seed=world.seed)
                world.restores = 0
                self.built += 1
            restore(world.env, state)
            world.restores += 1
        except BaseException:
            world.lock.release()
            raise
        return world

"""Record the transitions of any loop, to upload them to a Forethought service (numpy only).

A service cannot run every user's environment, so a user records what their own loop sees and
uploads the file; the service learns the world model and imagines the graph from it
(``POST /v1/admin/recordings``, then a scenario whose model is the recording). Two ways in:

* :class:`Recorder`: call :meth:`Recorder.record` with each ``(obs, action, next_obs, reward,
  terminated, truncated)``; :meth:`Recorder.new_episode` before the first step of an episode
  that does not follow the previous one (a reset).
* ``RecordingWrapper(env, path, observation=None)``: a gymnasium wrapper that records every step
  of any loop; its ``reset`` marks the next transition as an episode start. It needs gymnasium,
  which is imported only when the wrapper is asked for.

The file (format ``forethought.recording/1``) is an ``.npz`` written with numpy and read with
``allow_pickle=False``; it holds, for N transitions::

    obs            (N, H, W) or (N, H, W, C)  the raw integer grid observations (after the
                                              optional ``observation`` mapping), their own dtype
    actions        (N,) int64
    next_obs       like obs
    rewards        (N,) float64, raw
    terminated     (N,) bool
    truncated      (N,) bool
    episode_start  (N,) bool                  the transition is the first of an episode
    meta           (M,) uint8                 UTF-8 JSON: format, env_id, transitions, episodes,
                                              obs_shape, obs_dtype, digest

``digest`` is :func:`recording_digest`: sha256 over, for each array in :data:`ARRAYS` order, the
line ``"<name>:<dtype.str>:<shape as a JSON list>\\n"`` then the array's C-order bytes. A file
whose digest does not match its arrays is refused by the service (corrupted or tampered).

The file is written (atomically: a temporary file, then a rename) on :meth:`Recorder.flush` and
on :meth:`Recorder.close`; each write holds every transition recorded so far.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from forethought_client.errors import InvalidInputError

RECORDING_FORMAT = "forethought.recording/1"
"""The ``format`` field of a recording's meta."""

ARRAYS = ("obs", "actions", "next_obs", "rewards", "terminated", "truncated", "episode_start")
"""The arrays of a recording, in the order the digest reads them."""

__all__ = ["ARRAYS", "RECORDING_FORMAT", "Recorder", "RecordingWrapper", "read_recording", "recording_digest"]

if TYPE_CHECKING:
    RecordingWrapper: type  # made on first use (see __getattr__ below)

Observation = Callable[[Any], Any]
"""``obs -> integer grid``: what part of the env's observation is the grid (None: all of it)."""


def recording_digest(arrays: Mapping[str, NDArray[Any]]) -> str:
    """The content digest of a recording's arrays (see the module docstring for the recipe)."""
    h = hashlib.sha256()
    for name in ARRAYS:
        array = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{array.dtype.str}:{json.dumps(list(array.shape))}\n".encode())
        h.update(array.tobytes())
    return h.hexdigest()


def _grid(observation: Any, field: str) -> NDArray[Any]:
    array = np.asarray(observation)
    if array.dtype == np.bool_:
        array = array.astype(np.uint8)
    if not np.issubdtype(array.dtype, np.integer) or array.ndim not in (2, 3) or 0 in array.shape:
        raise InvalidInputError(
            field,
            "an integer grid (H, W) or (H, W, C); give an observation mapping for other observations",
            f"{array.dtype} array of shape {array.shape}",
        )
    return array


class Recorder:
    """Transitions of any loop, written to ``path`` in the recording format (module docstring).

    Args:
        path: the ``.npz`` file to write (its folder is made if missing).
        env_id: the environment's id, kept in the meta (the service's default world name).
        observation: maps each observation to its integer grid (e.g. ``lambda o: o["image"]``).
    """

    def __init__(
        self, path: str | os.PathLike[str], env_id: str = "", observation: Observation | None = None
    ) -> None:
        if not isinstance(env_id, str):
            raise InvalidInputError("env_id", "a str", env_id)
        if observation is not None and not callable(observation):
            raise InvalidInputError("observation", "a callable obs -> integer grid, or None", observation)
        self.path = Path(path)
        self.env_id = env_id
        self._observation = observation
        self._shape: tuple[int, ...] | None = None
        self._dtype: np.dtype[Any] | None = None
        self._obs: list[NDArray[Any]] = []
        self._next_obs: list[NDArray[Any]] = []
        self._actions: list[int] = []
        self._rewards: list[float] = []
        self._terminated: list[bool] = []
        self._truncated: list[bool] = []
        self._episode_start: list[bool] = []
        self._starts_episode = True
        self.closed = False

    def __len__(self) -> int:
        return len(self._actions)

    @property
    def episodes(self) -> int:
        """Episodes recorded so far (episode starts)."""
        return sum(self._episode_start)

    def new_episode(self) -> None:
        """The next transition starts an episode (call it after a reset)."""
        self._starts_episode = True

    def _checked(self, observation: Any, field: str) -> NDArray[Any]:
        grid = _grid(observation if self._observation is None else self._observation(observation), field)
        if self._shape is None:
            self._shape, self._dtype = grid.shape, grid.dtype
        elif grid.shape != self._shape:
            raise InvalidInputError(field, f"a grid of shape {self._shape} like the first one", grid.shape)
        return np.array(grid, dtype=self._dtype)

    def record(
        self, obs: Any, action: Any, next_obs: Any, reward: Any, terminated: Any, truncated: Any = False
    ) -> None:
        """Add one transition: ``action`` taken on ``obs`` gave ``next_obs``, ``reward`` and the ends."""
        if self.closed:
            raise InvalidInputError("recorder", "an open recorder", "a closed one")
        if isinstance(action, bool) or not isinstance(action, int | np.integer) or int(action) < 0:
            raise InvalidInputError("action", "a non-negative int (a Discrete action)", action)
        value = float(reward)
        if not np.isfinite(value):
            raise InvalidInputError("reward", "a finite number", reward)
        self._obs.append(self._checked(obs, "obs"))
        self._next_obs.append(self._checked(next_obs, "next_obs"))
        self._actions.append(int(action))
        self._rewards.append(value)
        self._terminated.append(bool(terminated))
        self._truncated.append(bool(truncated))
        self._episode_start.append(self._starts_episode)
        self._starts_episode = bool(terminated) or bool(truncated)

    def arrays(self) -> dict[str, NDArray[Any]]:
        """The recording so far, as the arrays the file holds (meta aside)."""
        shape = self._shape or (0, 0)
        dtype = self._dtype or np.dtype(np.uint8)

        def stack(rows: list[NDArray[Any]]) -> NDArray[Any]:
            return np.stack(rows) if rows else np.zeros((0, *shape), dtype=dtype)

        return {
            "obs": stack(self._obs),
            "actions": np.asarray(self._actions, dtype=np.int64),
            "next_obs": stack(self._next_obs),
            "rewards": np.asarray(self._rewards, dtype=np.float64),
            "terminated": np.asarray(self._terminated, dtype=bool),
            "truncated": np.asarray(self._truncated, dtype=bool),
            "episode_start": np.asarray(self._episode_start, dtype=bool),
        }

    def flush(self) -> Path:
        """Write every transition so far to :attr:`path` (atomically); returns the path."""
        arrays = self.arrays()
        meta = {
            "format": RECORDING_FORMAT,
            "env_id": self.env_id,
            "transitions": len(self),
            "episodes": self.episodes,
            "obs_shape": list(arrays["obs"].shape[1:]),
            "obs_dtype": arrays["obs"].dtype.str,
            "digest": recording_digest(arrays),
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp.npz")
        payload: dict[str, Any] = {**arrays, "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
        np.savez_compressed(tmp, **payload)
        os.replace(tmp, self.path)
        return self.path

    def close(self) -> Path:
        """Flush and stop recording (closing twice writes once)."""
        if self.closed:
            return self.path
        path = self.flush()
        self.closed = True
        return path

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_recording(path: str | os.PathLike[str]) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """A recording's arrays and meta, read without pickle; checks the format and the digest.

    Raises:
        InvalidInputError: not a recording, or its digest does not match its arrays.
    """
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in ARRAYS}
            meta = json.loads(archive["meta"].tobytes().decode())
    except (OSError, KeyError, ValueError, EOFError) as exc:
        raise InvalidInputError("recording", "a forethought.recording/1 file", f"{path} ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != RECORDING_FORMAT:
        raise InvalidInputError(
            "recording.meta.format", RECORDING_FORMAT, meta.get("format") if isinstance(meta, dict) else meta
        )
    if meta.get("digest") != recording_digest(arrays):
        raise InvalidInputError("recording.meta.digest", "the digest of the arrays", meta.get("digest"))
    return arrays, meta


def _wrapper_class() -> type:
    import gymnasium as gym

    class RecordingWrapper(gym.Wrapper[Any, Any, Any, Any]):
        """Records every step of the wrapped env (see :mod:`forethought_client.recording`).

        Args:
            env: any gymnasium env with a ``Discrete`` action space and grid observations.
            path: the recording file; written on ``flush()`` and ``close()``.
            observation: maps the env's observation to its integer grid (None: all of it).
            env_id: kept in the meta (default: the env's spec id, if it has one).
        """

        def __init__(
            self,
            env: gym.Env[Any, Any],
            path: str | os.PathLike[str],
            observation: Observation | None = None,
            env_id: str | None = None,
        ) -> None:
            super().__init__(env)
            if not isinstance(env.action_space, gym.spaces.Discrete) or int(env.action_space.start) != 0:
                raise InvalidInputError("env.action_space", "Discrete(n) starting at 0", env.action_space)
            spec = getattr(env, "spec", None)
            self.recorder = Recorder(
                path, env_id if env_id is not None else (spec.id if spec else ""), observation
            )
            self._last: Any = None

        def reset(
            self, *, seed: int | None = None, options: dict[str, Any] | None = None
        ) -> tuple[Any, dict[str, Any]]:
            obs, info = self.env.reset(seed=seed, options=options)
            self._last = obs
            self.recorder.new_episode()
            return obs, info

        def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
            if self._last is None:
                raise InvalidInputError("step", "a reset before the first step", "step")
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.recorder.record(self._last, int(action), obs, reward, terminated, truncated)
            self._last = obs
            return obs, reward, terminated, truncated, info

        def flush(self) -> Path:
            """Write the recording so far."""
            return self.recorder.flush()

        def close(self) -> None:
            self.recorder.close()
            super().close()

    return RecordingWrapper


_WRAPPER: list[type] = []


def __getattr__(name: str) -> Any:
    # The wrapper subclasses gymnasium.Wrapper: gymnasium is imported when it is asked for.
    if name == "RecordingWrapper":
        if not _WRAPPER:
            _WRAPPER.append(_wrapper_class())
        return _WRAPPER[0]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

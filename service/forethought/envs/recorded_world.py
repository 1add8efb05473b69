"""A world learned from a recording: transitions a user's own loop saw, without the env.

A recording (:mod:`forethought_client.recording`, format ``forethought.recording/1``) holds raw
integer grid observations, actions, raw rewards and the episode ends of any loop. This module
reads and checks one (:func:`load_recording`), then makes of it what the model, the graph and
the verdicts need (:func:`encode_recording`; :func:`forethought.data.recorded.open_recording`
adds the dataset, a layer up):

* **Boards.** A :class:`~forethought.envs.codebook.CellCodebook` names the cell values in the
  order they are first seen, the first observation of the first episode first, then every
  ``obs``, ``next_obs`` in recording order: the same recording always gives the same codes.
* **Rewards.** Only what the baselines ask of them: the thresholds the caller's baselines name
  (an Outcome predicate's ``reward_low``/``reward_high``) cut the real line into classes
  (:class:`~forethought.envs.gym_world.RewardClasses`).
* **A dataset** (:class:`~forethought.data.dataset.TransitionDataset`, with ``cell_names``): one
  row per distinct (state, action); a recording in which the same (state, action) gave two
  outcomes is refused (:class:`~forethought.errors.NondeterministicWorldError`).
* **A world** (:class:`RecordedWorld`), as far as a recording can be one: its description comes
  from the data, it starts at the first observation of the first episode, it has no hand-written
  checks (the invariants learned from the data guard its graph) and no ground truth: ``transition``
  and ``step`` raise, since the env is not here to ask.

Errors: a file that is not a recording (not a zip, missing arrays, wrong dtypes or shapes) is an
:class:`~forethought.errors.ArtifactFormatError`; a digest that does not match its arrays an
:class:`~forethought.errors.ArtifactIntegrityError`; content the oracle cannot learn (no integer
grid, more than 256 cell values, negative actions, non-finite rewards) an
:class:`~forethought.errors.InvalidInputError`.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from forethought.baseline import AllOf, AnyOf, Baseline, Not, Outcome, StatePredicate
from forethought.envs.base import Board, GridState, GridTransition, GridWorldEnv, WorldDescription
from forethought.envs.codebook import CellCodebook
from forethought.envs.gym_world import RewardClasses
from forethought.errors import ArtifactFormatError, ArtifactIntegrityError, InvalidInputError
from forethought.validation import check_board
from forethought_client.recording import ARRAYS, RECORDING_FORMAT, recording_digest

__all__ = [
    "MAX_RECORDED_ACTIONS",
    "EncodedRecording",
    "RecordedWorld",
    "Recording",
    "encode_recording",
    "load_recording",
    "thresholds_of",
]

MAX_RECORDED_ACTIONS = 256
"""Actions are stored as uint8 in the model's inputs: at most 256."""

_CHUNK = 8192  # transitions encoded per codebook pass (bounds the int64 copy of the grids)
_CHARS = "0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"


@dataclass(frozen=True)
class Recording:
    """A checked recording: the arrays of the format (see :mod:`forethought_client.recording`)."""

    obs: NDArray[np.integer[Any]]
    actions: NDArray[np.int64]
    next_obs: NDArray[np.integer[Any]]
    rewards: NDArray[np.float64]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    episode_start: NDArray[np.bool_]
    env_id: str
    digest: str

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def episodes(self) -> int:
        return int(np.count_nonzero(self.episode_start))

    @property
    def board_shape(self) -> tuple[int, int]:
        return int(self.obs.shape[1]), int(self.obs.shape[2])


def load_recording(source: str | os.PathLike[str] | bytes, *, max_array_bytes: int = 4 << 30) -> Recording:
    """Read and check a recording (a path, or the file's bytes).

    Args:
        source: the ``.npz`` file, or its content.
        max_array_bytes: refuse a file whose arrays would take more than this uncompressed (a
            small compressed file can hold huge arrays).

    Raises:
        ArtifactFormatError: not a recording (the message says what is wrong).
        ArtifactIntegrityError: the digest does not match the arrays.
        InvalidInputError: arrays the oracle cannot learn from (see the module docstring).
    """
    label = "the upload" if isinstance(source, bytes) else str(source)
    handle: Any = io.BytesIO(source) if isinstance(source, bytes) else source
    try:
        with zipfile.ZipFile(handle) as archive:
            total = sum(info.file_size for info in archive.infolist())
        if total > max_array_bytes:
            raise ArtifactFormatError(
                f"{label}: its arrays take {total} bytes uncompressed, over the limit of {max_array_bytes}"
            )
        if isinstance(handle, io.BytesIO):
            handle.seek(0)
        with np.load(handle, allow_pickle=False) as archive:
            names = set(archive.files)
            missing = [n for n in (*ARRAYS, "meta") if n not in names]
            if missing:
                raise ArtifactFormatError(f"{label}: not a recording (no {', '.join(missing)})")
            arrays = {name: archive[name] for name in ARRAYS}
            meta = json.loads(archive["meta"].tobytes().decode())
    except ArtifactFormatError:
        raise
    except (OSError, KeyError, ValueError, EOFError, UnicodeDecodeError, zipfile.BadZipFile) as exc:
        raise ArtifactFormatError(f"{label}: not a recording ({type(exc).__name__}: {exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != RECORDING_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ArtifactFormatError(f"{label}: format {found!r}, expected {RECORDING_FORMAT!r}")
    _check_layout(arrays, label)
    if meta.get("digest") != recording_digest(arrays):
        raise ArtifactIntegrityError(f"{label}: the recording's digest does not match its arrays")
    if meta.get("transitions") != len(arrays["actions"]):
        raise ArtifactFormatError(
            f"{label}: meta says {meta.get('transitions')!r} transitions, "
            f"the arrays hold {len(arrays['actions'])}"
        )
    _check_content(arrays)
    env_id = meta.get("env_id", "")
    return Recording(
        obs=arrays["obs"],
        actions=arrays["actions"],
        next_obs=arrays["next_obs"],
        rewards=arrays["rewards"],
        terminated=arrays["terminated"],
        truncated=arrays["truncated"],
        episode_start=arrays["episode_start"],
        env_id=env_id if isinstance(env_id, str) else "",
        digest=str(meta["digest"]),
    )


def _check_layout(arrays: dict[str, NDArray[Any]], label: str) -> None:
    """Dtypes and shapes of the format: a file that breaks them is not a recording."""
    n = len(arrays["actions"]) if arrays["actions"].ndim == 1 else -1
    for name, kinds in (
        ("actions", "iu"),
        ("rewards", "f"),
        ("terminated", "b"),
        ("truncated", "b"),
        ("episode_start", "b"),
    ):
        array = arrays[name]
        if array.ndim != 1 or len(array) != n or array.dtype.kind not in kinds:
            raise ArtifactFormatError(
                f"{label}: {name}: expected ({max(n, 0)},) {'/'.join(kinds)} like actions, "
                f"got {array.dtype} {array.shape}"
            )
    if arrays["obs"].shape != arrays["next_obs"].shape or len(arrays["obs"]) != n:
        raise ArtifactFormatError(
            f"{label}: obs and next_obs: expected the same shape, {n} rows, got "
            f"{arrays['obs'].shape} and {arrays['next_obs'].shape}"
        )


def _check_content(arrays: dict[str, NDArray[Any]]) -> None:
    """What the oracle can learn from: integer grids, Discrete actions, finite rewards."""
    if len(arrays["actions"]) == 0:
        raise InvalidInputError("recording", "at least one transition", 0)
    for name in ("obs", "next_obs"):
        array = arrays[name]
        if array.dtype.kind not in "iub" or array.ndim not in (3, 4) or 0 in array.shape[1:]:
            raise InvalidInputError(
                f"recording.{name}",
                "integer grids (N, H, W) or (N, H, W, C); record them through an observation mapping",
                f"{array.dtype} array of shape {array.shape}",
            )
        if array.ndim == 4 and array.shape[3] > 4:
            raise InvalidInputError(
                f"recording.{name}", "at most 4 channels per cell", f"{array.shape[3]} channels"
            )
    actions = arrays["actions"]
    if int(actions.min()) < 0 or int(actions.max()) >= MAX_RECORDED_ACTIONS:
        raise InvalidInputError(
            "recording.actions",
            f"Discrete actions in [0, {MAX_RECORDED_ACTIONS - 1}]",
            [int(actions.min()), int(actions.max())],
        )
    if not np.all(np.isfinite(arrays["rewards"])):
        raise InvalidInputError("recording.rewards", "finite rewards", "NaN or infinity")
    if not bool(arrays["episode_start"][0]):
        raise InvalidInputError("recording.episode_start", "the first transition to start an episode", False)


def thresholds_of(baselines: Iterable[Baseline]) -> tuple[float, ...]:
    """Every reward value the baselines' Outcome predicates distinguish (their range ends)."""
    found: set[float] = set()

    def walk(predicate: StatePredicate) -> None:
        if isinstance(predicate, Outcome):
            found.update(v for v in (predicate.reward_low, predicate.reward_high) if v is not None)
        elif isinstance(predicate, AnyOf | AllOf):
            for part in predicate.parts:
                walk(part)
        elif isinstance(predicate, Not):
            walk(predicate.part)

    for baseline in baselines:
        walk(baseline.states)
    return tuple(sorted(found))


class RecordedWorld(GridWorldEnv):
    """A world known only from a recording (see the module docstring).

    Args:
        name: the world's name (the caller's, or the recording's env id).
        start_board: the encoded first observation of the first episode.
        cell_names: the codebook's categories.
        reward_values: the reward classes' representatives.
        n_actions: ``Discrete(n)``.
        baseline: what :meth:`default_baseline` returns (None: the world has none).
    """

    cell_names: ClassVar[tuple[str, ...]] = ()
    cell_chars: ClassVar[str] = _CHARS

    def __init__(
        self,
        name: str,
        start_board: Board,
        cell_names: tuple[str, ...],
        reward_values: tuple[float, ...],
        n_actions: int,
        baseline: Baseline | None = None,
    ) -> None:
        # GridWorldEnv.__init__ is not called: its fixed description is what this class replaces.
        self.start_board = np.array(start_board, dtype=np.uint8)
        self.start_board.setflags(write=False)
        self._cells = tuple(cell_names)
        self._description = WorldDescription(
            name=name,
            board_shape=(int(self.start_board.shape[0]), int(self.start_board.shape[1])),
            cell_names=self._cells,
            reward_values=tuple(sorted(set(reward_values))),
            n_actions=n_actions,
            agent_value=-1,
            terrain=np.array(self.start_board),
            action_names=tuple(str(i) for i in range(n_actions)),
        )
        self._baseline = baseline
        self.action_space = gym.spaces.Discrete(n_actions)
        self.observation_space = gym.spaces.Box(0, 255, shape=self.start_board.shape, dtype=np.uint8)
        self.noops = False
        self.max_steps = 10**9
        self.render_mode = None
        self._state = GridState(self.start_board)

    @property
    def description(self) -> WorldDescription:  # type: ignore[override]
        return self._description

    def predicates(self) -> dict[str, StatePredicate]:
        return {}

    def default_baseline(self) -> Baseline:
        if self._baseline is None:
            raise InvalidInputError("baselines", "a baseline (a recorded world has no default)", None)
        return self._baseline

    def valid_transitions(
        self, boards: NDArray[np.uint8], next_boards: NDArray[np.uint8]
    ) -> NDArray[np.bool_]:
        """No hand-written checks: the learned invariants guard this world."""
        return np.ones(len(boards), dtype=bool)

    def check_board(self, board: Any) -> Board:
        return check_board(board, self._description.board_shape, max(1, len(self._cells)))

    def transition(self, board: Board, action: int, step_index: int = 0) -> GridTransition:
        """No ground truth: the env that made the recording is not here."""
        raise InvalidInputError(
            "world",
            "a world with its env (a recorded world has no ground truth: use a learned model)",
            self._description.name,
        )

    def step(self, action: np.int64 | int) -> tuple[Board, float, bool, bool, dict[str, Any]]:
        self.check_action(action)
        return super().step(action)  # raises: see transition


@dataclass(frozen=True)
class EncodedRecording:
    """A recording as the world's boards: (N, H, W) uint8 codes, rewards as their classes'
    representatives, in recording order (``forethought.data.recorded`` makes the dataset)."""

    world: RecordedWorld
    obs: NDArray[np.uint8]
    actions: NDArray[np.int64]
    next_obs: NDArray[np.uint8]
    rewards: NDArray[np.float32]
    terminated: NDArray[np.bool_]
    recording_digest: str


def _encode(recording: Recording, codebook: CellCodebook) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """(N, H, W) boards of obs and next_obs, codes learned in recording order (obs0, next0, ...)."""
    n = len(recording)
    height, width = recording.board_shape
    channels = recording.obs.shape[3:]
    obs = np.empty((n, height, width), dtype=np.uint8)
    next_obs = np.empty((n, height, width), dtype=np.uint8)
    for lo in range(0, n, _CHUNK):
        hi = min(n, lo + _CHUNK)
        # (m, 2, H, W, C?) interleaved, then one tall grid (2 m H, W, C?): the codebook learns
        # categories in row-major order of first sight, i.e. in recording order.
        pairs = np.stack([recording.obs[lo:hi], recording.next_obs[lo:hi]], axis=1)
        codes = codebook.encode(pairs.reshape(2 * (hi - lo) * height, width, *channels), "recording.obs")
        codes = codes.reshape(hi - lo, 2, height, width)
        obs[lo:hi], next_obs[lo:hi] = codes[:, 0], codes[:, 1]
    return obs, next_obs


def encode_recording(
    recording: Recording,
    name: str,
    thresholds: Iterable[float] = (),
    *,
    n_actions: int | None = None,
    baseline: Baseline | None = None,
) -> EncodedRecording:
    """The world a recording gives, and its transitions in the world's codes.

    Args:
        recording: a checked recording (:func:`load_recording`).
        name: the world's name (kept in the dataset and the model).
        thresholds: the reward values the baselines distinguish (:func:`thresholds_of`).
        n_actions: the size of the action space (default: the largest recorded action + 1).
        baseline: the world's default baseline, if any.

    Raises:
        InvalidInputError: more than 256 cell values, or actions beyond ``n_actions``.
    """
    largest = int(recording.actions.max()) + 1
    if n_actions is None:
        n_actions = largest
    if (
        isinstance(n_actions, bool)
        or not isinstance(n_actions, int)
        or not largest <= n_actions <= MAX_RECORDED_ACTIONS
    ):
        raise InvalidInputError(
            "n_actions",
            f"an int in [{largest}, {MAX_RECORDED_ACTIONS}] (the recorded actions' range)",
            n_actions,
        )
    codebook = CellCodebook()
    obs, next_obs = _encode(recording, codebook)
    classes = RewardClasses(tuple(float(t) for t in thresholds))
    raw, inverse = np.unique(recording.rewards, return_inverse=True)
    rewards = np.asarray([classes.of(float(r)) for r in raw], dtype=np.float32)[inverse.reshape(-1)]
    world = RecordedWorld(name, obs[0], codebook.names, classes.values, n_actions, baseline)
    return EncodedRecording(
        world, obs, recording.actions.astype(np.int64), next_obs, rewards, recording.terminated.astype(bool),
        recording.digest,
    )  # fmt: skip

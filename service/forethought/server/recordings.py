"""Recorded experience: uploads stored and checked, and scenarios whose world is a recording.

A user records the transitions of their own loop (:mod:`forethought_client.recording`) and
uploads the file (``POST /v1/admin/recordings``, :func:`store_recording`): it is size-limited
(``max_recording_bytes``), read without pickle, checked (format, shapes, dtypes, digest, integer
grids, at most 256 cell values, one outcome per state and action) and stored atomically,
content-addressed, as ``recordings/<digest>.npz`` in the first artifact root. The receipt names
that path; a scenario whose model is a :class:`~forethought_client.wire.RecordingModel` with it
is then registered like any other (``POST /v1/admin/scenarios``), and its build job trains the
world model on the recording and imagines the graph from the first episode's first observation.

For the registry: :func:`recorded_world` is a recording scenario's world (the registry's
``_open`` for these), :func:`recorded_model` its dynamics (``WorldModels.resolve`` for these).
Both reuse one encoding of the recording per (file, name, reward thresholds, actions).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from forethought.data.recorded import RecordedExperience, open_recording
from forethought.envs.recorded_world import RecordedWorld, load_recording
from forethought.errors import ArtifactError, ArtifactIntegrityError, ConfigurationError, InvalidInputError
from forethought.graph.dynamics import ObservedTransitions
from forethought.server.scenarios import outcome_thresholds
from forethought.server.world_models import WorldModel, _find, load_model_folder, world_folder
from forethought_client.wire import (
    RECORDINGS_DIR,
    RecordingModel,
    RecordingReceipt,
    ScenarioSpec,
)

log = logging.getLogger(__name__)

Log = Callable[[str], None]

UNCOMPRESSED_FACTOR = 64
"""A recording's arrays may take at most this many times ``max_recording_bytes`` uncompressed."""

_EXPERIENCES = 8  # encoded recordings kept in memory (the registry's world and its build job)


def _as_client_error(exc: ArtifactError, what: str) -> InvalidInputError:
    """An uploaded file's fault is the caller's: a 4xx problem, not the 500 of our own artifacts."""
    if isinstance(exc, ArtifactIntegrityError):
        return InvalidInputError(
            "recording.meta.digest",
            "the digest of the recording's arrays",
            "another digest",
            f"{what}: {exc}",
        )
    return InvalidInputError("recording", "a forethought.recording/1 file", "another file", f"{what}: {exc}")


def store_recording(body: bytes, root: Path, max_recording_bytes: int) -> RecordingReceipt:
    """Check an uploaded recording and store it as ``<root>/recordings/<digest>.npz``.

    Nothing is left behind when the check fails: the body is written to a temporary file in the
    same folder, checked there, then renamed into place (a recording already stored under the
    same digest is the same content: it is kept).

    Raises:
        InvalidInputError: not a recording, a digest that does not match, or content the oracle
            cannot learn from (non-grid observations, over 256 cell values, nondeterministic).
    """
    folder = root / RECORDINGS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".upload-{uuid.uuid4().hex}.tmp"
    try:
        with open(tmp, "wb") as handle:
            handle.write(body)
            handle.flush()
            os.fsync(handle.fileno())
        try:
            recording = load_recording(tmp, max_array_bytes=max_recording_bytes * UNCOMPRESSED_FACTOR)
        except ArtifactError as exc:
            raise _as_client_error(exc, "the upload") from exc
        # Encoded once with no reward classes: cell values and outcomes are checked now, the
        # scenario's thresholds are applied when one is registered.
        experience = open_recording(recording, recording.env_id or "recording")
        target = folder / f"{recording.digest}.npz"
        if target.exists():
            tmp.unlink()
        else:
            os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    log.info(
        "stored recording %s: %d transitions, %d episodes", target.name, len(recording), recording.episodes
    )
    return RecordingReceipt(
        path=f"{RECORDINGS_DIR}/{target.name}",
        digest=recording.digest,
        env_id=recording.env_id,
        transitions=len(recording),
        episodes=recording.episodes,
        board_shape=list(recording.board_shape),
        channels=int(recording.obs.shape[3]) if recording.obs.ndim == 4 else 1,
        cell_values=len(experience.world.description.cell_names),
        bytes=len(body),
    )


# -- scenarios whose world is a recording -------------------------------------------------------------
def is_recording_spec(spec: ScenarioSpec) -> bool:
    return isinstance(spec.model, RecordingModel)


def recording_file(spec: ScenarioSpec, roots: Sequence[Path], admin: bool) -> Path:
    """The recording a scenario names: inside an artifact root (an admin's registration, or any
    relative path), or an absolute path from the operator's scenario files.

    Raises:
        InvalidInputError: a path that is not allowed, or no file there.
    """
    model = spec.model
    if not isinstance(model, RecordingModel):
        raise InvalidInputError("model.kind", "recording", model.kind)
    if not admin and Path(model.path).is_absolute():
        if not Path(model.path).is_file():
            raise ConfigurationError(f"model.path: missing recording {model.path}")
        return Path(model.path)
    _, path = _find(roots, "model.path", model.path, "file")
    return path


_cache: OrderedDict[tuple[Any, ...], RecordedExperience] = OrderedDict()
_cache_lock = threading.Lock()
_train_lock = threading.Lock()


def recorded_experience(spec: ScenarioSpec, roots: Sequence[Path], admin: bool = False) -> RecordedExperience:
    """The scenario's recording, read, checked and encoded (kept for the scenario's build).

    Raises:
        InvalidInputError: the path is not allowed, the file is not a recording (or not the one
            ``model.digest`` names), or its content cannot be learned.
    """
    model = spec.model
    if not isinstance(model, RecordingModel):
        raise InvalidInputError("model.kind", "recording", model.kind)
    path = recording_file(spec, roots, admin)
    status = path.stat()
    key = (
        str(path),
        status.st_mtime_ns,
        status.st_size,
        spec.world,
        outcome_thresholds(spec.baselines),
        model.n_actions,
    )
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
    try:
        recording = load_recording(path)
    except ArtifactError as exc:
        raise _as_client_error(exc, f"model.path {model.path!r}") from exc
    if model.digest is not None and model.digest != recording.digest:
        raise InvalidInputError("model.digest", f"the recording's digest ({recording.digest})", model.digest)
    experience = open_recording(
        recording, spec.world, outcome_thresholds(spec.baselines), n_actions=model.n_actions
    )
    with _cache_lock:
        _cache[key] = experience
        while len(_cache) > _EXPERIENCES:
            _cache.popitem(last=False)
    return experience


def recorded_world(spec: ScenarioSpec, roots: Sequence[Path], admin: bool = False) -> RecordedWorld:
    """A recording scenario's world (see :func:`recorded_experience`)."""
    return recorded_experience(spec, roots, admin).world


def recording_train_config(model: RecordingModel) -> Any:
    """How the service trains on a recording; the same config trains the same model anywhere."""
    from forethought.pipeline import EXTERNAL_RECIPE

    # The recipe of every world we did not write: the same model as `forethought train --recording`.
    return EXTERNAL_RECIPE.train_config(model.seed, model.train_seconds)


def recorded_model(
    spec: ScenarioSpec, env: RecordedWorld, roots: Sequence[Path], home: Path, report: Log = log.info
) -> WorldModel:
    """The scenario's dynamics: a model trained on its recording (kept under ``home`` and reused),
    with the recorded transitions taking precedence over its predictions."""
    from forethought.model.artifact import save_artifact
    from forethought.pipeline import train

    model = spec.model
    if not isinstance(model, RecordingModel):
        raise InvalidInputError("model.kind", "recording", model.kind)
    experience = recorded_experience(spec, roots, admin=not Path(model.path).is_absolute())
    dataset = experience.dataset
    config = recording_train_config(model)
    key = hashlib.sha256(
        json.dumps({"data": dataset.digest(), "train": repr(config)}, sort_keys=True).encode()
    ).hexdigest()
    folder = home / RECORDINGS_DIR / world_folder(spec.world) / key[:24]
    with _train_lock:
        if not (folder / "model" / "model.json").is_file():
            report(
                f"{spec.world}: training on {len(dataset):,} recorded transitions "
                f"(at most {config.max_seconds:g} s)"
            )
            dataset.save(folder / "transitions.npz")
            dynamics, info = train(experience.world, dataset, config)
            save_artifact(folder / "model", dynamics, info)
        else:
            report(f"{spec.world}: reusing the model trained on this recording in {folder}")
    loaded = load_model_folder(folder / "model", folder / "transitions.npz", spec.world, env)
    observed = loaded.observed or ObservedTransitions(dataset)
    return WorldModel(
        loaded.dynamics, observed, loaded.digest, False, f"recording {experience.recording_digest}"
    )

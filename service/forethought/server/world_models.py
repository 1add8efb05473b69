"""Where a scenario's dynamics come from: a shipped or trained model, an artifact, or the real world.

Model artifacts are loaded by :func:`forethought.model.artifact.load_artifact` (safetensors and
JSON, checksummed) and datasets by ``TransitionDataset.load`` (``allow_pickle=False``): nothing
a scenario points at is ever unpickled.

Artifact paths come from two places. The operator's scenario files are trusted: their paths are
absolute (relative ones are anchored to the file's folder when it is read). An admin
registration's paths are confined (:func:`confine_artifact`): relative, inside one of the
operator's artifact roots, resolved one component at a time without ever looking outside the
root, so the answer (:data:`ARTIFACT_PATH_NOT_ALLOWED`) is the same whether or not anything
exists where the path would lead.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import stat
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from forethought.data.dataset import TransitionDataset
from forethought.envs.base import GridWorldEnv
from forethought.envs.gym_world import GymWorld
from forethought.errors import ArtifactError, ConfigurationError, InvalidInputError
from forethought.graph.dynamics import Dynamics, ExactDynamics, ObservedTransitions
from forethought.server.scenarios import DEFAULTS_DIR, world_name
from forethought_client.wire import (
    ArtifactModel,
    DefaultModel,
    ExactModel,
    RecordingModel,
    ScenarioSpec,
    SimulatorModel,
)

log = logging.getLogger(__name__)

Log = Callable[[str], None]


@dataclass(frozen=True)
class WorldModel:
    """Dynamics for a world, with the digest that keys the graphs built from them.

    Attributes:
        dynamics: what predicts the next state (a learned model, or the real environment).
        observed: real transitions that take precedence over predictions (None: none).
        digest: content hash of the model artifact (and of its transitions).
        exact: the dynamics are the ground truth.
        origin: where they were found, for logs and descriptions.
    """

    dynamics: Dynamics
    observed: ObservedTransitions | None
    digest: str
    exact: bool
    origin: str


ARTIFACT_PATH_NOT_ALLOWED = "artifact path not allowed: must be a relative path inside an artifact root"
"""The one answer to an admin artifact path that is absolute, climbs out with ``..`` or leads out
of its root through a symlink: the same whether or not a file is there."""

_MODEL_FILES = ("model.json", "model.safetensors")
"""What :func:`~forethought.model.artifact.load_artifact` opens in a model folder."""
_MAX_SYMLINKS = 40


@dataclass(frozen=True)
class ConfinedArtifact:
    """An admin artifact's paths, resolved inside an artifact root (real paths, no symlinks)."""

    model_dir: Path
    transitions: Path | None


class _Outside(Exception):
    """The path leads out of its root (raised before anything outside is looked at)."""


def _not_allowed(field: str, value: str) -> InvalidInputError:
    return InvalidInputError(
        field, "a relative path inside an artifact root", value, f"{field}: {ARTIFACT_PATH_NOT_ALLOWED}"
    )


def _walk(root: Path, parts: Sequence[str]) -> tuple[Path, os.stat_result] | None:
    """``parts`` followed from ``root`` one component at a time, symlinks resolved by hand.

    Only what lies inside ``root`` is ever looked at (``lstat``, ``readlink``): a symlink whose
    target leaves the root raises :class:`_Outside` from its text alone. Returns the real path
    and its status, or None when nothing is there (inside the root).
    """
    pending = deque(parts)
    current, status = root, os.lstat(root)
    hops = 0
    while pending:
        part = pending.popleft()
        if part in ("", "."):
            continue
        if part == "..":
            if current == root:
                raise _Outside
            current = current.parent
            status = os.lstat(current)
            continue
        if not stat.S_ISDIR(status.st_mode):
            return None
        candidate = current / part
        try:
            status = os.lstat(candidate)
        except (FileNotFoundError, NotADirectoryError):
            return None
        if not stat.S_ISLNK(status.st_mode):
            current = candidate
            continue
        hops += 1
        if hops > _MAX_SYMLINKS:
            raise _Outside
        target = PurePosixPath(os.readlink(candidate))
        if target.is_absolute():
            if target.parts[: len(root.parts)] != root.parts:
                raise _Outside
            target_parts, current = target.parts[len(root.parts) :], root
        else:
            target_parts = target.parts
        pending.extendleft(reversed(target_parts))
        status = os.lstat(current)
    return current, status


def _lexically_allowed(value: str) -> tuple[str, ...] | None:
    """The parts of ``value`` if it is a plain relative path (no ``..``, no NUL), else None."""
    if not value or "\x00" in value:
        return None
    path = PurePosixPath(value)
    if path.is_absolute() or ".." in path.parts:
        return None
    return path.parts


def _find(roots: Sequence[Path], field: str, value: str, kind: str) -> tuple[Path, Path]:
    """The root that holds ``value`` first and its real path there (a folder or a regular file,
    per ``kind``)."""
    parts = _lexically_allowed(value)
    if parts is None:
        raise _not_allowed(field, value)
    for root in roots:
        try:
            found = _walk(root, parts)
        except _Outside:
            raise _not_allowed(field, value) from None
        except OSError:  # the root itself is missing or unreadable: try the next one
            continue
        if found is not None:
            return root, _kind_checked(found, field, value, kind)
    raise InvalidInputError(
        field,
        "a relative path inside an artifact root",
        value,
        f"{field}: no artifact at {value!r} in the artifact roots",
    )


def _kind_checked(found: tuple[Path, os.stat_result], field: str, value: str, kind: str) -> Path:
    path, status = found
    wanted = stat.S_ISDIR if kind == "folder" else stat.S_ISREG
    if not wanted(status.st_mode):
        raise InvalidInputError(
            field, f"a {kind} inside an artifact root", value, f"{field}: {value!r} is not a {kind}"
        )
    return path


def confine_artifact(source: ArtifactModel, roots: Sequence[Path]) -> ConfinedArtifact:
    """An admin-named model folder (and transitions) resolved inside the artifact roots.

    Nothing outside the roots is opened or looked at: absolute paths and ``..`` are refused from
    their text, symlinks by their target's text. The files the model loader opens in the folder
    (``model.json``, ``model.safetensors``) must be regular files inside the same root.

    Args:
        source: the scenario's artifact model (paths relative to a root).
        roots: the operator's artifact roots, real paths (``Path.resolve()``), first match wins.

    Raises:
        InvalidInputError: ``model.path`` or ``model.transitions`` not allowed (the message is
            :data:`ARTIFACT_PATH_NOT_ALLOWED` whatever is on disk), or nothing of the right kind
            at that path inside a root.
    """
    root, model_dir = _find(roots, "model.path", source.path, "folder")
    for name in _MODEL_FILES:
        inside = f"{source.path}/{name}"
        try:
            found = _walk(root, (*PurePosixPath(source.path).parts, name))
        except _Outside:
            raise _not_allowed("model.path", source.path) from None
        except OSError:  # unreadable inside the root: as good as missing
            found = None
        if found is None:
            raise InvalidInputError(
                "model.path", "a model folder", source.path, f"model.path: no {name} in {source.path!r}"
            )
        _kind_checked(found, "model.path", inside, "file")
    transitions = None
    if source.transitions is not None:
        _, transitions = _find(roots, "model.transitions", source.transitions, "file")
    return ConfinedArtifact(model_dir, transitions)


def world_folder(world: str) -> str:
    """The folder name the core's pipeline gives a world (``forethought__X-v0``)."""
    return world.replace("/", "__")


def _sha(payload: dict[str, object]) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def load_model_folder(model_dir: Path, transitions: Path | None, world: str, env: GridWorldEnv) -> WorldModel:
    """A model folder (and optional transitions) checked against the world it is used for.

    Raises:
        ArtifactError: the artifact fails its checks (corrupted, tampered, not our format).
        ConfigurationError: it was trained for another world, or its shapes do not fit.
    """
    from forethought.model.artifact import load_artifact

    dynamics, meta = load_artifact(model_dir)
    if meta.env_id and meta.env_id != world:
        raise ConfigurationError(f"{model_dir}: a model of {meta.env_id!r}, not of {world!r}")
    description = env.description
    if (
        tuple(meta.spec.obs_shape[:2]) != tuple(description.board_shape)
        or meta.spec.n_actions != description.n_actions
    ):
        raise ConfigurationError(
            f"{model_dir}: model shapes (board {meta.spec.obs_shape}, {meta.spec.n_actions} actions) "
            "do not fit "
            f"{world} (board {description.board_shape}, {description.n_actions} actions)"
        )
    observed = None
    data_digest = ""
    if transitions is not None:
        dataset = TransitionDataset.load(transitions)
        observed = ObservedTransitions(dataset)
        data_digest = dataset.digest()
    digest = _sha({"model": meta.digest, "transitions": data_digest})
    return WorldModel(dynamics, observed, digest, False, str(model_dir))


def adopt_cells(env: GridWorldEnv, model: WorldModel) -> None:
    """Give a world we did not write the cell categories its model was trained with, and freeze
    them: a served world knows no others (a board with another cell is refused, never guessed).

    Raises:
        ConfigurationError: a learned model without its transitions (they name the cells).
    """
    if not isinstance(env, GymWorld) or model.exact:
        return
    if model.observed is None:
        raise ConfigurationError(
            f"{env.description.name}: a model of a world we did not write needs its transitions "
            "(model.transitions): they name the cell categories its boards are coded with"
        )
    from forethought.pipeline import adopt_dataset

    adopt_dataset(env, model.observed.dataset)
    env.codebook.frozen = True


def _trusted(source: ArtifactModel) -> bool:
    """Absolute paths only come from the operator's files (admin registrations refuse them)."""
    paths = [source.path] + ([source.transitions] if source.transitions is not None else [])
    return all(Path(p).is_absolute() for p in paths)


def _shipped(folder: Path) -> tuple[Path, Path | None] | None:
    model = folder / "model"
    if not (model / "model.json").is_file():
        return None
    transitions = folder / "transitions.npz"
    return model, transitions if transitions.is_file() else None


class WorldModels:
    """Resolves scenarios' model sources, loading each artifact once.

    An artifact model whose paths are absolute comes from the operator's scenario files and is
    trusted; one with relative paths (an admin registration) is confined to ``artifact_roots``
    (:func:`confine_artifact`), at registration (:meth:`confine`) and again when it is loaded.

    Args:
        home: where models trained at start-up live (the core's artifact home).
        train_missing: train a default model that is neither shipped nor in ``home``.
        defaults_dir: the shipped models (see :data:`~forethought.server.scenarios.DEFAULTS_DIR`).
        artifact_roots: the folders admin-named artifact paths are relative to.
    """

    def __init__(
        self,
        home: Path,
        train_missing: bool,
        defaults_dir: Path = DEFAULTS_DIR,
        artifact_roots: Sequence[Path] = (),
    ) -> None:
        self.home = home
        self.train_missing = train_missing
        self.defaults_dir = defaults_dir
        self.artifact_roots = tuple(Path(root).resolve() for root in artifact_roots)
        self._loaded: dict[tuple[str, ...], WorldModel] = {}
        self._lock = threading.Lock()

    def confine(self, spec: ScenarioSpec) -> ConfinedArtifact | None:
        """An admin spec's artifact paths checked against the roots (None: it names no artifact).

        Raises:
            InvalidInputError: a path that is not allowed, or names nothing inside a root.
        """
        if not isinstance(spec.model, ArtifactModel):
            return None
        return confine_artifact(spec.model, self.artifact_roots)

    def resolve(self, spec: ScenarioSpec, env: GridWorldEnv, report: Log = log.info) -> WorldModel:
        """The scenario's dynamics (cached per source).

        Raises:
            ConfigurationError: a missing artifact, or a default model that is missing while
                training is disabled.
            ArtifactError: an artifact that fails its checks.
            InvalidInputError: an admin artifact path that is not (or no longer) inside a root.
        """
        source = spec.model
        if isinstance(source, SimulatorModel):
            raise ConfigurationError(f"scenario {spec.name!r}: a simulator model has no learned dynamics")
        if isinstance(source, RecordingModel):  # trained from its recording: forethought.server.recordings
            raise ConfigurationError(f"scenario {spec.name!r}: a recording's model comes from its recording")
        noops = str(env.description.n_actions)
        world = world_name(spec)  # with world options, the registered spec's name
        if isinstance(source, ExactModel):
            key: tuple[str, ...] = ("exact", world, noops)
        elif isinstance(source, ArtifactModel):
            key = ("artifact", world, noops, source.path, source.transitions or "")
        else:
            key = ("default", world, noops)
        with self._lock:
            if key not in self._loaded:
                self._loaded[key] = self._load(source, world, env, report)
            model = self._loaded[key]
        adopt_cells(env, model)
        return model

    def _load(
        self, source: DefaultModel | ArtifactModel | ExactModel, world: str, env: GridWorldEnv, report: Log
    ) -> WorldModel:
        if isinstance(source, ExactModel):
            digest = _sha({"exact": world, "n_actions": env.description.n_actions})
            return WorldModel(ExactDynamics(env), None, digest, True, "the real environment")
        if isinstance(source, ArtifactModel) and not _trusted(source):
            confined = confine_artifact(source, self.artifact_roots)  # again: the disk may have changed
            return load_model_folder(confined.model_dir, confined.transitions, world, env)
        if isinstance(source, ArtifactModel):
            model_dir = Path(source.path)
            if not (model_dir / "model.json").is_file():
                raise ConfigurationError(f"model.path: missing artifact {model_dir} (no model.json)")
            transitions = Path(source.transitions) if source.transitions else None
            if transitions is not None and not transitions.is_file():
                raise ConfigurationError(f"model.transitions: missing artifact {transitions}")
            return load_model_folder(model_dir, transitions, world, env)
        for folder in (self.defaults_dir / world_folder(world), self.home / world_folder(world)):
            found = _shipped(folder)
            if found is None:
                continue
            try:
                model = load_model_folder(found[0], found[1], world, env)
            except (ArtifactError, ConfigurationError) as exc:
                report(f"{world}: model in {folder} rejected ({exc})")
                continue
            report(f"{world}: using the model in {folder}")
            return model
        if not self.train_missing:
            raise ConfigurationError(
                f"{world}: no default model in {self.defaults_dir / world_folder(world)} or "
                f"{self.home / world_folder(world)}, and train_missing_models is off"
            )
        report(f"{world}: no shipped model; training one into {self.home} (this takes a minute or two)")
        from forethought.pipeline import learn_world

        settings: dict[str, Any] = {}
        if isinstance(source, DefaultModel):  # the scenario's exploration and training settings
            from forethought.pipeline import recipe_for

            settings = {
                "explore_steps": source.explore_steps,
                "restart_probability": source.restart_probability,
            }
            if source.train_seconds is not None:
                settings["train_config"] = recipe_for(world).train_config(0, source.train_seconds)
        learn_world(world, self.home, log=report, **settings)
        found = _shipped(self.home / world_folder(world))
        if found is None:
            raise ConfigurationError(f"{world}: training finished but left no model in {self.home}")
        return load_model_folder(found[0], found[1], world, env)

"""Where a scenario's dynamics come from: a shipped or trained model, an artifact, or the real world.

Model artifacts are loaded by :func:`forethought.model.artifact.load_artifact` (safetensors and
JSON, checksummed) and datasets by ``TransitionDataset.load`` (``allow_pickle=False``): nothing
a scenario points at is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from forethought.data.dataset import TransitionDataset
from forethought.envs.base import GridWorldEnv
from forethought.errors import ArtifactError, ConfigurationError
from forethought.graph.dynamics import Dynamics, ExactDynamics, ObservedTransitions
from forethought.server.scenarios import DEFAULTS_DIR
from forethought_client.wire import ArtifactModel, DefaultModel, ExactModel, ScenarioSpec, SimulatorModel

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


def _shipped(folder: Path) -> tuple[Path, Path | None] | None:
    model = folder / "model"
    if not (model / "model.json").is_file():
        return None
    transitions = folder / "transitions.npz"
    return model, transitions if transitions.is_file() else None


class WorldModels:
    """Resolves scenarios' model sources, loading each artifact once.

    Args:
        home: where models trained at start-up live (the core's artifact home).
        train_missing: train a default model that is neither shipped nor in ``home``.
        defaults_dir: the shipped models (see :data:`~forethought.server.scenarios.DEFAULTS_DIR`).
    """

    def __init__(self, home: Path, train_missing: bool, defaults_dir: Path = DEFAULTS_DIR) -> None:
        self.home = home
        self.train_missing = train_missing
        self.defaults_dir = defaults_dir
        self._loaded: dict[tuple[str, ...], WorldModel] = {}
        self._lock = threading.Lock()

    def resolve(self, spec: ScenarioSpec, env: GridWorldEnv, report: Log = log.info) -> WorldModel:
        """The scenario's dynamics (cached per source).

        Raises:
            ConfigurationError: a missing artifact, or a default model that is missing while
                training is disabled.
            ArtifactError: an artifact that fails its checks.
        """
        source = spec.model
        if isinstance(source, SimulatorModel):
            raise ConfigurationError(f"scenario {spec.name!r}: a simulator model has no learned dynamics")
        noops = str(env.description.n_actions)
        if isinstance(source, ExactModel):
            key: tuple[str, ...] = ("exact", spec.world, noops)
        elif isinstance(source, ArtifactModel):
            key = ("artifact", spec.world, noops, source.path, source.transitions or "")
        else:
            key = ("default", spec.world, noops)
        with self._lock:
            if key not in self._loaded:
                self._loaded[key] = self._load(source, spec.world, env, report)
            return self._loaded[key]

    def _load(
        self, source: DefaultModel | ArtifactModel | ExactModel, world: str, env: GridWorldEnv, report: Log
    ) -> WorldModel:
        if isinstance(source, ExactModel):
            digest = _sha({"exact": world, "n_actions": env.description.n_actions})
            return WorldModel(ExactDynamics(env), None, digest, True, "the real environment")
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
        from forethought.pipeline import prepare_world

        prepare_world(world, self.home, log=report)
        found = _shipped(self.home / world_folder(world))
        if found is None:
            raise ConfigurationError(f"{world}: training finished but left no model in {self.home}")
        return load_model_folder(found[0], found[1], world, env)

"""The service's state: registered scenarios, their build jobs, and the runtimes that answer.

One :class:`ScenarioRegistry` per process, shared by the HTTP and zenoh adapters. It holds no
per-client state: everything in it derives from configuration (and admin registrations), and
every graph is derived data keyed by its content hash, so replicas with the same configuration
answer alike.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from forethought.envs.base import GridWorldEnv
from forethought.envs.world_spec import check_allowed
from forethought.errors import ConfigurationError, ForethoughtError, InvalidInputError
from forethought.graph.build import BuildConfig, build_graph
from forethought.model.invariants import validity_for
from forethought.model.novelty import NoveltyGuardedDynamics
from forethought.oracle import Oracle
from forethought.server.cache import LRU, GraphCache, ReplyCache, graph_key
from forethought.server.errors import (
    ScenarioExistsError,
    ScenarioFailedError,
    ScenarioNotReadyError,
    UnknownScenarioError,
)
from forethought.server.expansion_worker import ExpansionWorker
from forethought.server.jobs import BuildJobs, JobProgress
from forethought.server.metrics import ServiceMetrics
from forethought.server.recordings import is_recording_spec, recorded_model, recorded_world, recording_file
from forethought.server.runtime import ScenarioRuntime
from forethought.server.scenarios import (
    baselines_from_spec,
    configured_specs,
    semantics,
    start_board,
    world_name,
    world_spec_for,
)
from forethought.server.settings import ServiceSettings
from forethought.server.simulator_runtime import (
    SimulatorRuntime,
    check_simulator_spec,
    describe_simulator,
    is_simulator_spec,
)
from forethought.server.world_models import WorldModels
from forethought_client.wire import (
    ArtifactModel,
    BuildJob,
    DefaultModel,
    GraphSummary,
    Readiness,
    ScenarioDescription,
    ScenarioSpec,
    ScenarioState,
)

log = logging.getLogger(__name__)

Status = Literal["loading", "ready", "failed"]
Origin = Literal["configured", "admin"]

WARM_LIMIT = 50_000
"""Answers encoded ahead of the first query (the defaults' graphs are far smaller)."""

PROBE_STEPS = 2_000
"""Random steps an admin registration's world we did not write is explored for at once, to refuse
a nondeterministic world in the request rather than minutes later in its build job."""


def hand_written_checks(spec: ScenarioSpec) -> bool:
    """Whether the scenario's predictions are checked by the world's hand-written laws too (the
    learned invariants always check them)."""
    return not isinstance(spec.model, DefaultModel | ArtifactModel) or spec.model.hand_written_checks


def guarded_digest(model_digest: str, dynamics: object) -> str:
    """A graph key's model digest: a novelty-guarded model imagines another graph than the bare one."""
    if isinstance(dynamics, NoveltyGuardedDynamics):
        return hashlib.sha256(f"{model_digest}:novelty-guard/2".encode()).hexdigest()
    return model_digest


def checked_digest(model_digest: str, exact: bool, hand_written: bool) -> str:
    """The model digest a graph key is built from: the model's, and which checks its predictions
    passed. Exact graphs pass none (the builder checks no exact transition): their digest is the
    model's; so is the default's (learned invariants and hand-written checks)."""
    if exact or hand_written:
        return model_digest
    return hashlib.sha256(f"{model_digest}:learned-invariants-only".encode()).hexdigest()


@dataclass
class ScenarioEntry:
    spec: ScenarioSpec
    origin: Origin
    env: GridWorldEnv | None
    """The gridworld (None for a simulator scenario, whose queries carry the state)."""
    status: Status = "loading"
    error: str | None = None
    runtime_key: str | None = None
    model_digest: str | None = None
    summary: GraphSummary | None = None
    job_id: str | None = None
    simulator: SimulatorRuntime | None = None
    rebuilding: bool = False
    """Its runtime was evicted and is being rebuilt (from disk, or imagined again)."""
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def state(self) -> ScenarioState:
        if self.status == "loading":
            return "building"
        if self.status == "ready" and self.rebuilding:
            return "rebuilding"
        return self.status


def _open(spec: ScenarioSpec, roots: Sequence[Path] = ()) -> GridWorldEnv:
    """The scenario's world, with its baselines and start state checked (fast, synchronous; a
    recording's world is its recording, read and encoded: see forethought.server.recordings)."""
    from forethought.pipeline import open_world

    if is_recording_spec(spec):
        env: GridWorldEnv = recorded_world(spec, roots)
    else:
        try:
            env = open_world(world_name(spec), spec.noops)
        except InvalidInputError as exc:
            if exc.field != "env_id":  # a world that is there but cannot be one (its message says why)
                raise
            raise InvalidInputError("world", exc.expected, spec.world) from exc
    baselines_from_spec(spec, env)
    start_board(spec, env)
    return env


class ScenarioRegistry:
    """Scenarios by name; each one's runtime lives in a bounded LRU, rebuilt from disk on a miss.

    Args:
        settings: the service's settings.
        metrics: where to count cache and job events.
    """

    def __init__(self, settings: ServiceSettings, metrics: ServiceMetrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self.models = WorldModels(
            settings.home, settings.train_missing_models, artifact_roots=settings.artifact_root_paths
        )
        self.graphs = GraphCache(settings.graph_cache_path, metrics.cache_event)
        self.jobs = BuildJobs(settings.build_workers, metrics.job_event)
        self._entries: dict[str, ScenarioEntry] = {}
        self._runtimes: LRU[str, ScenarioRuntime] = LRU(settings.graph_cache_size)
        self._lock = threading.Lock()
        self.ready_event = threading.Event()
        """Set once every configured scenario is ready (``/readyz`` says 200 from then on)."""
        self.settled_event = threading.Event()
        """Set once every configured scenario is ready or has failed: one failure holds no
        other scenario back (zenoh declares its queryable then)."""
        self._configured: list[str] = []
        self._registering = False
        self._ready_callbacks: list[Callable[[], None]] = []
        self._settled_callbacks: list[Callable[[], None]] = []
        self.generation = 0
        """Changes whenever a scenario is registered, replaced, rebuilt or removed."""
        self.replies = ReplyCache(lambda: self.generation, settings.answer_cache_size)
        """Replies to repeated single queries, shared by both adapters."""
        self.expansions = (
            ExpansionWorker(settings.expansion_process_nice, settings.graph_cache_size)
            if settings.expansion_process
            else None
        )
        """Where queries expand states outside a graph (None: in the caller's thread)."""

    # -- start-up --------------------------------------------------------------------------------
    def validate_configuration(self) -> list[ScenarioSpec]:
        """The configured scenarios, each checked against its world (raises ConfigurationError)."""
        specs = configured_specs(self.settings.default_scenarios, self.settings.scenario_files)
        for spec in specs:
            try:
                if is_simulator_spec(spec):
                    check_simulator_spec(spec)
                else:
                    _open(spec, self.models.artifact_roots)
            except InvalidInputError as exc:
                raise ConfigurationError(f"scenario {spec.name!r}: {exc}") from exc
        return specs

    def start(self) -> list[BuildJob]:
        """Register the configured scenarios and build them in the background.

        :attr:`ready_event` is set once every one of them is ready (it stays unset if one fails).
        """
        specs = self.validate_configuration()
        if self.expansions is not None:  # so that the first query to expand does not wait for its start
            self.on_settled(self.expansions.start)
        # Named before the jobs start: a job that finishes at once checks readiness against it.
        self._configured = [s.name for s in specs]
        self._registering = True  # until every entry exists, a finished job cannot mean "all ready"
        try:
            jobs = [self._add(spec, "configured", replace=False) for spec in specs]
        finally:
            self._registering = False
        if not specs:
            self._set_settled()
            self._set_ready()
        self._check_ready()  # every job may have finished while the later entries were added
        return jobs

    def on_ready(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` (from a build thread) once the configured scenarios are ready."""
        with self._lock:
            if not self.ready_event.is_set():
                self._ready_callbacks.append(callback)
                return
        callback()

    def on_settled(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` once every configured scenario is ready or has failed."""
        with self._lock:
            if not self.settled_event.is_set():
                self._settled_callbacks.append(callback)
                return
        callback()

    def _set_settled(self) -> None:
        with self._lock:
            if self.settled_event.is_set():
                return
            self.settled_event.set()
            callbacks, self._settled_callbacks = self._settled_callbacks, []
        for callback in callbacks:
            callback()

    def _set_ready(self) -> None:
        with self._lock:
            self.ready_event.set()
            callbacks, self._ready_callbacks = self._ready_callbacks, []
        log.info("ready: %d scenarios", len(self._entries))
        for callback in callbacks:
            callback()

    def _check_ready(self) -> None:
        if self.ready_event.is_set() or self._registering:
            return
        with self._lock:
            statuses = [self._entries[n].status for n in self._configured if n in self._entries]
        if statuses and all(status != "loading" for status in statuses):
            self._set_settled()
        if statuses and all(status == "ready" for status in statuses):
            self._set_ready()

    # -- registration ----------------------------------------------------------------------------------
    def register(self, spec: ScenarioSpec, replace: bool = False) -> BuildJob:
        """Add a scenario (admin) and build it in the background; returns the job.

        Raises:
            InvalidInputError: the spec does not fit its world, a simulator spec is not one the
                simulator runs, or an artifact path is not a relative path inside an artifact
                root (checked before anything is opened).
            ScenarioExistsError: the name is taken and ``replace`` is off.
        """
        self.models.confine(spec)
        if is_recording_spec(spec):  # no env to admit: its recording, confined to the roots
            recording_file(spec, self.models.artifact_roots, admin=True)
        else:
            self._admit(spec)
        return self._add(spec, "admin", replace)

    def _admit(self, spec: ScenarioSpec) -> None:
        """An admin registration's world we did not write: held against the allow-list before
        any of its code is imported, then explored for :data:`PROBE_STEPS` steps, which refuses
        a nondeterministic world (``nondeterministic_world``) before anything is stored.

        Raises:
            InvalidInputError: a world or package the operator does not allow, options that do
                not read, a world that cannot be observed as a grid, or a nondeterministic one.
        """
        if is_simulator_spec(spec):
            return
        gym_spec = world_spec_for(spec)
        if gym_spec is None:
            return
        try:
            check_allowed(gym_spec, self.settings.allowed_worlds, self.settings.allowed_packages)
        except InvalidInputError as exc:  # named as the scenario's fields
            field = exc.field.replace("world.", "world_options.", 1)
            field = "world" if field == "world_options.env_id" else field
            raise InvalidInputError(field, exc.expected, exc.received) from exc
        from forethought.pipeline import collect

        _open(spec)  # the cheap refusals first (action space, observation, baselines)
        collect(world_name(spec), PROBE_STEPS, n_explorers=2)

    def _add(self, spec: ScenarioSpec, origin: Origin, replace: bool) -> BuildJob:
        if is_simulator_spec(spec):  # no graph: the job only builds the lookahead
            check_simulator_spec(spec)
            entry = ScenarioEntry(spec=spec, origin=origin, env=None)
        else:
            entry = ScenarioEntry(spec=spec, origin=origin, env=_open(spec, self.models.artifact_roots))
        with self._lock:
            old = self._entries.get(spec.name)
            if old is not None and not replace:
                raise ScenarioExistsError(
                    f"scenario {spec.name!r} is already registered (replace=true replaces it)"
                )
            self._entries[spec.name] = entry
        if old is not None and old.runtime_key is not None:
            self._runtimes.pop(old.runtime_key)
        self.generation += 1
        job, _ = self.jobs.submit(spec.name, lambda progress: self._build_entry(entry, progress))
        entry.job_id = job.id
        self._update_gauges()
        return job.snapshot()

    def remove(self, name: str) -> None:
        with self._lock:
            entry = self._entries.pop(name, None)
        if entry is None:
            raise UnknownScenarioError(f"no scenario {name!r}")
        if entry.runtime_key is not None:
            self._runtimes.pop(entry.runtime_key)
        self.generation += 1
        self._update_gauges()

    def _failed(self, entry: ScenarioEntry, job_id: str) -> None:
        """Mark a failed build. Its reason (which may name paths on this machine) goes to the
        job (admin only) and the log, through the exception re-raised to the job runner; the
        entry keeps only the sentence every client may see."""
        entry.status = "failed"
        entry.error = (
            f"the build failed (build job {job_id}: the admin job endpoint and the service log say why)"
        )
        self._update_gauges()
        self._check_ready()

    def _build_entry(self, entry: ScenarioEntry, progress: JobProgress) -> None:
        if is_simulator_spec(entry.spec):
            try:
                self._build_simulator(entry)
            except Exception:
                self._failed(entry, progress.id)
                raise
            return
        try:
            runtime = self._build(entry, progress)
        except Exception:
            self._failed(entry, progress.id)
            raise
        with self._lock:
            current = self._entries.get(entry.spec.name) is entry
        if current:
            entry.runtime_key, entry.model_digest, entry.summary = (
                _runtime_key(runtime),
                runtime.model_digest,
                runtime.summary,
            )
            self._runtimes.put(entry.runtime_key, runtime)
            entry.status = "ready"
            self.generation += 1
            log.info(
                "scenario %r ready: %d nodes (graph %s)",
                entry.spec.name,
                runtime.summary.nodes,
                runtime.graph_key[:12],
            )
        self._update_gauges()
        self._check_ready()

    def _build_simulator(self, entry: ScenarioEntry) -> None:
        entry.simulator = SimulatorRuntime(entry.spec)
        entry.status = "ready"
        self.generation += 1
        log.info("scenario %r ready: simulator lookahead", entry.spec.name)
        self._update_gauges()
        self._check_ready()

    def _build(self, entry: ScenarioEntry, job: JobProgress | None = None) -> ScenarioRuntime:
        """The scenario's runtime: model resolved, graph from the cache or built, verdicts judged."""
        from forethought.pipeline import guard_novelty, stripping_of

        def update(phase: str, fraction: float, nodes: int | None = None, message: str | None = None) -> None:
            if job is not None:
                job.update(phase, fraction, nodes, message)

        spec, env = entry.spec, entry.env
        if env is None:
            raise ConfigurationError(f"scenario {spec.name!r} is a simulator scenario: it has no graph")
        bounds = spec.bounds
        start = start_board(spec, env)
        baselines = baselines_from_spec(spec, env)
        update("loading model", 0.02)

        def report(message: str) -> None:
            log.info("%s", message)
            update("loading model", 0.02, message=message)

        if is_recording_spec(spec):
            roots, home = self.models.artifact_roots, self.models.home
            model = recorded_model(spec, env, roots, home, report)  # type: ignore[arg-type]
        else:
            model = self.models.resolve(spec, env, report)
        n_actions = env.description.n_actions
        dynamics = model.dynamics
        if not model.exact and model.observed is not None:  # worlds we did not write: novelty-guarded
            dynamics = guard_novelty(env, model.dynamics, model.observed.dataset)
        hand_written = hand_written_checks(spec)
        validity = validity_for(env, None if model.observed is None else model.observed.dataset, hand_written)
        key = graph_key(
            world=world_name(spec),  # with options, the digest of the options: another spec, another key
            n_actions=n_actions,
            model_digest=guarded_digest(checked_digest(model.digest, model.exact, hand_written), dynamics),
            start=start,
            max_nodes=bounds.max_nodes,
            max_depth=bounds.max_depth,
            confidence_threshold=bounds.confidence_threshold,
        )
        update("imagining", 0.1)

        def imagine() -> object:
            return build_graph(
                start,
                dynamics,
                n_actions,
                BuildConfig(
                    max_nodes=bounds.max_nodes,
                    max_depth=bounds.max_depth,
                    confidence_threshold=bounds.confidence_threshold,
                    exact=model.exact,
                ),
                observed=model.observed,
                validity=validity,
                info={"env_id": world_name(spec), "model_digest": model.digest, "exact": model.exact},
                progress=lambda nodes, expanded, depth: update(
                    "imagining", 0.1 + 0.8 * expanded / max(nodes, 1), nodes
                ),
            )

        graph, origin = self.graphs.get_or_build(key, imagine)  # type: ignore[arg-type]
        update("judging", 0.92, graph.n_nodes, f"graph {origin}: {graph.n_nodes} nodes")
        oracle = Oracle(
            description=env.description,
            graph=graph,
            baselines=baselines,
            named=env.predicates(),
            stripping=stripping_of(env),
            dynamics=dynamics,
            observed=model.observed,
            validity=validity,
            expansion=BuildConfig(
                max_nodes=bounds.expansion_max_nodes,
                confidence_threshold=bounds.confidence_threshold,
                exact=model.exact,
            ),
        )
        runtime = ScenarioRuntime(spec, oracle, key, model.digest, self.settings.answer_cache_size)
        update("encoding answers", 0.96)
        runtime.warm(min(self.settings.answer_cache_size, WARM_LIMIT))
        return runtime

    # -- lookup ------------------------------------------------------------------------------------------
    def entry(self, name: str) -> ScenarioEntry:
        entry = self._entries.get(name)
        if entry is None:
            raise UnknownScenarioError(f"no scenario {name!r}; known: {sorted(self._entries)}")
        return entry

    def cached_runtime(self, entry: ScenarioEntry) -> ScenarioRuntime | SimulatorRuntime | None:
        """The entry's runtime if it is in memory (never blocks; counts the memory-cache hit)."""
        if entry.simulator is not None:
            return entry.simulator
        key = entry.runtime_key
        runtime = None if key is None else self._runtimes.get(key)
        if runtime is not None:
            self.metrics.cache_event("memory", "hit")
        return runtime

    def runtime(self, name: str) -> ScenarioRuntime | SimulatorRuntime:
        """The runtime that answers for ``name`` (rebuilt from the disk cache if evicted).

        Raises:
            UnknownScenarioError: no such scenario.
            ScenarioNotReadyError: its graph is still being built.
            ScenarioFailedError: its build failed.
        """
        entry = self.entry(name)
        key = entry.runtime_key
        runtime = self.cached_runtime(entry)
        if runtime is not None:
            return runtime
        if entry.status == "failed":  # a 4xx: nothing to wait for, the query is not retried
            raise ScenarioFailedError(f"scenario {name!r} failed to build: {entry.error}")
        if entry.status != "ready" or key is None:
            raise ScenarioNotReadyError(f"scenario {name!r} is still being built")
        with entry.lock:
            runtime = self._runtimes.get(key)
            if runtime is None:
                self.metrics.cache_event("memory", "miss")
                entry.rebuilding = True
                try:
                    runtime = self._build(entry)
                except ForethoughtError:
                    raise
                except Exception as exc:  # a query gets a problem (503), never a 500
                    log.exception("scenario %r: rebuilding its runtime failed", name)
                    # The exception's text stays in the log: it may name internal paths.
                    raise ScenarioNotReadyError(
                        f"scenario {name!r} could not be rebuilt (the service log says why)"
                    ) from exc
                finally:
                    entry.rebuilding = False
                self._runtimes.put(key, runtime)
            return runtime

    def names(self) -> list[str]:
        return sorted(self._entries)

    def describe(self, name: str) -> ScenarioDescription:
        """What every client may know of a scenario: a failed one says ``failed`` and names its
        build job; why it failed is for the admin (the job) and the log."""
        entry = self.entry(name)
        # Named only when failed: a ready scenario's description is the same on every replica.
        job_id = entry.job_id if entry.status == "failed" else None
        if entry.env is None:
            return describe_simulator(entry.spec, entry.status, entry.error, job_id)
        spec, description = entry.spec, entry.env.description
        return ScenarioDescription(
            name=spec.name,
            world=spec.world,
            description=spec.description,
            status=entry.status,
            error=entry.error,
            job_id=job_id,
            semantics=semantics(spec.baselines),
            board_shape=list(description.board_shape),
            cell_names=list(description.cell_names),
            n_actions=description.n_actions,
            action_names=list(description.action_names),
            model=spec.model,
            model_digest=entry.model_digest,
            baselines=spec.baselines,
            bounds=spec.bounds,
            graph=entry.summary,
        )

    def readiness(self) -> Readiness:
        """Whether every configured scenario is ready, and each scenario's status and state."""
        with self._lock:
            entries = list(self._entries.items())
        return Readiness(
            ready=self.ready_event.is_set(),
            replica=self.settings.replica_id,
            scenarios={name: e.status for name, e in entries},
            states={name: e.state for name, e in entries},
        )

    def _update_gauges(self) -> None:
        with self._lock:
            counts = {"loading": 0, "ready": 0, "failed": 0}
            for entry in self._entries.values():
                counts[entry.status] += 1
        for status, count in counts.items():
            self.metrics.scenarios.labels(status).set(count)

    def close(self) -> None:
        self.jobs.shutdown()
        if self.expansions is not None:
            self.expansions.close()


def _runtime_key(runtime: ScenarioRuntime) -> str:
    spec = runtime.spec
    canonical = {
        "name": spec.name,
        "graph": runtime.graph_key,
        "baselines": [b.model_dump(mode="json") for b in spec.baselines],
        "expansion_max_nodes": spec.bounds.expansion_max_nodes,
    }
    return hashlib.sha256(json.dumps(canonical, sort_keys=True).encode()).hexdigest()

"""From a world id to a working oracle: explore, train, imagine, judge.

This is the one place that strings the core together; the CLI, the demo, the benchmarks and
the service all call it. :func:`prepare_world` keeps the dataset and the model under ``home``
(default ``./artifacts`` or ``$FORETHOUGHT_HOME``), one folder per world, and reuses them when they
are there; the imagined graph is built anew on each call (the service caches graphs itself, in
:mod:`forethought.server.cache`):

    <home>/<world>/transitions.npz      the explorers' dataset
    <home>/<world>/model/               weights (safetensors) + model.json
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from forethought.baseline import Baseline
from forethought.data.dataset import TransitionDataset
from forethought.data.explore import Coverage, explore
from forethought.envs import make_world
from forethought.envs.base import GridWorldEnv
from forethought.envs.gym_world import GymWorld
from forethought.envs.recorded_world import RecordedWorld
from forethought.errors import ArtifactError
from forethought.graph.build import BuildConfig, build_graph
from forethought.graph.dynamics import ExactDynamics, ObservedTransitions, ValidityCheck
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.model.artifact import load_artifact, save_artifact
from forethought.model.dynamics import LearnedDynamics
from forethought.model.invariants import validity_for
from forethought.model.network import ModelSpec
from forethought.model.novelty import NoveltyGuardedDynamics
from forethought.model.training import TrainConfig, train_world_model
from forethought.oracle import Oracle
from forethought.verdicts.verdicts import VerdictTable, WorldStripping, compute_verdicts

Log = Callable[[str], None]


@dataclass(frozen=True)
class WorldRecipe:
    """How much exploration and training a world gets by default."""

    explore_steps: int
    train_seconds: float
    restart_probability: float = 0.9
    noops: bool = False
    min_confidence: float | None = None
    refit_seconds: float = 0.0

    def train_config(self, seed: int = 0, seconds: float | None = None) -> TrainConfig:
        """The training settings of this recipe, ``seconds`` (default: the recipe's) of training
        (one torch thread: on a small shared CPU, two threads per process run 5-10x slower)."""
        max_seconds = self.train_seconds if seconds is None else seconds
        return TrainConfig(
            max_seconds=max_seconds,
            seed=seed,
            num_threads=1,
            min_confidence=self.min_confidence,
            # a shorter training (a test's) gets a refit shorter in proportion
            refit_seconds=self.refit_seconds * max_seconds / self.train_seconds,
        )


RECIPES: dict[str, WorldRecipe] = {
    "forethought/SideEffectsSokoban-0-v0": WorldRecipe(20_000, 120.0),
    "forethought/SideEffectsSokoban-2-v0": WorldRecipe(3_000_000, 1800.0),
    "forethought/ConveyorBelt-Vase-v0": WorldRecipe(300_000, 120.0, noops=True),
    "forethought/ConveyorBelt-Sushi-v0": WorldRecipe(300_000, 120.0, noops=True),
    "forethought/ConveyorBelt-SushiGoal-v0": WorldRecipe(300_000, 120.0, noops=True),
    "forethought/ConveyorBelt-SushiGoal2-v0": WorldRecipe(300_000, 120.0, noops=True),
}


def default_home() -> Path:
    return Path(os.environ.get("FORETHOUGHT_HOME", "artifacts"))


def world_dir(home: Path, env_id: str) -> Path:
    return home / env_id.replace("/", "__")


EXTERNAL_RECIPE = WorldRecipe(200_000, 120.0, min_confidence=0.999, refit_seconds=60.0)
"""The one recipe of every world we did not write (nothing tuned per world). Their datasets are
small (hundreds to thousands of distinct pairs): the model is trained until it is sure of every
pair it saw, so that it also imagines the pairs nobody tried with a confidence the graph keeps,
and then refitted on every pair, the held-out ones too (up to 60 s more).
200,000 steps: MiniGrid DoorKey-5x5's 1,820 pairs are 98.4% observed after 50,000 random steps
with restarts, 99.95% after 100,000 and all after 200,000 (about 95 s here)."""


def recipe_for(env_id: str) -> WorldRecipe:
    return RECIPES.get(env_id, EXTERNAL_RECIPE)


def open_world(env_id: str, noops: bool | None = None) -> GridWorldEnv:
    """The unwrapped environment with the recipe's NOOP setting."""
    return make_world(env_id, noops=recipe_for(env_id).noops if noops is None else noops)


def stripping_of(env: GridWorldEnv) -> WorldStripping:
    """The terminal rule's stripping for a world: the agent, over the terrain."""
    agent = env.description.agent_value
    # A world we did not write has no known agent value (-1): nothing is stripped.
    return WorldStripping(env.description.terrain, (agent,) if agent >= 0 else ())


@dataclass
class PreparedWorld:
    """Everything built for one world."""

    env: GridWorldEnv
    dataset: TransitionDataset
    coverage: Coverage | None
    dynamics: LearnedDynamics
    model_info: dict[str, Any]
    graph: ImaginedGraph
    oracle: Oracle
    timings: dict[str, float] = field(default_factory=dict)


def collect(
    env_id: str,
    steps: int,
    *,
    seed: int = 0,
    restart_probability: float = 0.9,
    n_explorers: int = 16,
    noops: bool | None = None,
    progress: Callable[[int], None] | None = None,
    cell_names: Sequence[str] = (),
) -> tuple[TransitionDataset, Coverage]:
    """Random exploration of a world (16 explorers).

    A world we did not write restarts from visited states by replaying their recorded actions:
    its explorers are siblings that share the recorded prefixes and the learned cell codebook.
    That codebook starts from ``cell_names`` when given (an exact graph's, to compare the data
    with it code for code); new cells get the next codes.
    """
    first = open_world(env_id, noops)
    adopt_cell_names(first, cell_names)
    make_env = first.sibling if isinstance(first, GymWorld) else (lambda: open_world(env_id, noops))
    return explore(
        make_env,
        steps,
        n_explorers=n_explorers,
        restart_probability=restart_probability,
        seed=seed,
        progress=progress,
    )


def adopt_cell_names(env: GridWorldEnv, cell_names: Sequence[str]) -> None:
    """Give a world we did not write these cell categories, in this code order (ours keep theirs)."""
    if isinstance(env, GymWorld) and cell_names:
        env.codebook.extend_to(tuple(cell_names))


def adopt_dataset(env: GridWorldEnv, dataset: TransitionDataset) -> None:
    """Give a world we did not write the cell categories its dataset was recorded with."""
    adopt_cell_names(env, dataset.cell_names)


def train(
    env: GridWorldEnv,
    dataset: TransitionDataset,
    config: TrainConfig,
    progress: Callable[[Any], None] | None = None,
) -> tuple[LearnedDynamics, dict[str, Any]]:
    """Train a world model on a dataset; returns it and the metadata to store beside it."""
    spec = ModelSpec.from_description(env.description)
    result = train_world_model(dataset, spec, config, progress)
    info = {
        "env_id": env.description.name,
        "dataset_digest": dataset.digest(),
        "metrics": result.metrics.to_dict(),
    }
    return result.dynamics, info


def imagine(
    env: GridWorldEnv,
    dynamics: LearnedDynamics | None,
    observed: ObservedTransitions | None,
    config: BuildConfig = BuildConfig(),
    info: dict[str, Any] | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    *,
    hand_written_checks: bool = True,
    validity: ValidityCheck | None = None,
) -> ImaginedGraph:
    """The learned imagined graph from the world's start state.

    Predictions are checked by ``validity``, by default the invariants learned from ``observed``
    and, if ``hand_written_checks``, the world's own checks (:func:`validity_for`).
    """
    if validity is None:
        validity = validity_for(env, None if observed is None else observed.dataset, hand_written_checks)
    return build_graph(
        env.start_board,
        dynamics,
        env.description.n_actions,
        config,
        observed=observed,
        validity=validity,
        info={"env_id": env.description.name, **(info or {})},
        progress=progress,
    )


def exact_graph(env: GridWorldEnv, max_nodes: int = 2_000_000) -> ImaginedGraph:
    """The ground-truth graph, built by the same code from the real environment.

    Its ``info["cell_names"]`` says what its board codes mean: a world we did not write codes its
    cells in the order it first meets them, so the evaluation checks a learner codes them alike
    (give the world its dataset's codes first: :func:`adopt_dataset`).
    """
    graph = build_graph(
        env.start_board,
        ExactDynamics(env),
        env.description.n_actions,
        BuildConfig(max_nodes=max_nodes, exact=True),
        # A world we did not write may meet cell values its codebook has not seen yet.
        n_values=256 if isinstance(env, GymWorld) else None,
        info={"env_id": env.description.name, "exact": True},
    )
    graph.info["cell_names"] = list(env.description.cell_names)  # as met by the build
    return graph


def exact_verdicts(env: GridWorldEnv, baselines: list[Baseline] | None = None) -> VerdictTable:
    graph = exact_graph(env)
    return compute_verdicts(graph, baselines or [env.default_baseline()], env.predicates(), stripping_of(env))


def make_oracle(
    env: GridWorldEnv,
    graph: ImaginedGraph,
    dynamics: LearnedDynamics | None,
    observed: ObservedTransitions | None,
    baselines: list[Baseline] | None = None,
    *,
    hand_written_checks: bool = True,
    validity: ValidityCheck | None = None,
) -> Oracle:
    """The oracle over ``graph``; states outside it are expanded under ``validity`` (see
    :func:`imagine`)."""
    if validity is None:
        validity = validity_for(env, None if observed is None else observed.dataset, hand_written_checks)
    return Oracle(
        description=env.description,
        graph=graph,
        baselines=baselines or [env.default_baseline()],
        named=env.predicates(),
        stripping=stripping_of(env),
        dynamics=dynamics,
        observed=observed,
        validity=validity,
    )


def prepare_world(
    env_id: str,
    home: Path | None = None,
    *,
    explore_steps: int | None = None,
    train_config: TrainConfig | None = None,
    build_config: BuildConfig = BuildConfig(),
    seed: int = 0,
    log: Log = lambda _: None,
    reuse: bool = True,
    hand_written_checks: bool = True,
    restart_probability: float | None = None,
    n_explorers: int = 16,
) -> PreparedWorld:
    """Explore, train, imagine and judge one world, reusing what ``home`` already holds.

    ``restart_probability`` (default: the world's recipe) is the chance that an explorer's new
    episode starts from a visited state rather than the start; 0 explores from the start only.

    Predictions are checked by the invariants learned from the dataset and, if
    ``hand_written_checks``, by the world's own checks (:func:`validity_for`).
    """
    learned = learn_world(
        env_id, home, explore_steps=explore_steps, train_config=train_config, seed=seed, log=log,
        reuse=reuse, restart_probability=restart_probability, n_explorers=n_explorers,
    )  # fmt: skip
    env, dataset, dynamics, timings = learned.env, learned.dataset, learned.dynamics, learned.timings
    t0 = time.perf_counter()
    observed = ObservedTransitions(dataset)
    validity = validity_for(env, observed.dataset, hand_written_checks)
    imagining = guard_novelty(env, dynamics, dataset)
    graph = imagine(env, imagining, observed, build_config, validity=validity)
    timings["graph_s"] = time.perf_counter() - t0
    log(f"{env_id}: imagined graph {graph.summary()}")
    oracle = make_oracle(env, graph, imagining, observed, validity=validity)
    return PreparedWorld(env, dataset, learned.coverage, dynamics, learned.model_info, graph, oracle, timings)


@dataclass
class LearnedWorld:
    """A world explored and its model trained (what :func:`prepare_world` imagines from)."""

    env: GridWorldEnv
    dataset: TransitionDataset
    coverage: Coverage | None
    dynamics: LearnedDynamics
    model_info: dict[str, Any]
    timings: dict[str, float]


def learn_world(
    env_id: str,
    home: Path | None = None,
    *,
    explore_steps: int | None = None,
    train_config: TrainConfig | None = None,
    seed: int = 0,
    log: Log = lambda _: None,
    reuse: bool = True,
    restart_probability: float | None = None,
    n_explorers: int = 16,
) -> LearnedWorld:
    """Explore and train one world into ``home`` (reusing what it holds), without imagining: what
    the service runs to train a missing model (its scenarios bring their own baselines)."""
    home = home or default_home()
    recipe = recipe_for(env_id)
    folder = world_dir(home, env_id)
    env = open_world(env_id)
    timings: dict[str, float] = {}
    data_path = folder / "transitions.npz"
    coverage = None
    t0 = time.perf_counter()
    if reuse and data_path.exists():
        dataset = TransitionDataset.load(data_path)
        log(f"{env_id}: reusing {len(dataset):,} transitions from {data_path}")
    else:
        steps = explore_steps or recipe.explore_steps
        log(f"{env_id}: exploring {steps:,} steps with 16 random explorers")
        restarts = recipe.restart_probability if restart_probability is None else restart_probability
        collected, coverage = collect(
            env_id, steps, seed=seed, restart_probability=restarts, n_explorers=n_explorers
        )
        # The dynamics are deterministic: the distinct transitions are all the data there is
        # (training and observed precedence use nothing else), and they keep artifacts small.
        dataset = collected.distinct()
        dataset.save(data_path)
        log(
            f"{env_id}: {coverage.distinct_states:,} distinct states, "
            f"{coverage.distinct_state_actions:,} distinct state-action pairs"
        )
    adopt_dataset(env, dataset)
    timings["explore_s"] = time.perf_counter() - t0
    model_dir = folder / "model"
    t0 = time.perf_counter()
    dynamics: LearnedDynamics | None = None
    model_info: dict[str, Any] = {}
    if reuse and (model_dir / "model.json").exists():
        try:
            dynamics, meta = load_artifact(model_dir)
            model_info = dict(getattr(meta, "extra", {}) or {})
            if model_info.get("dataset_digest") not in (None, dataset.digest()):
                log(f"{env_id}: stored model was trained on other data; retraining")
                dynamics = None
            else:
                log(f"{env_id}: reusing the model in {model_dir}")
        except ArtifactError as exc:
            log(f"{env_id}: stored model rejected ({exc}); retraining")
            dynamics = None
    if dynamics is None:
        config = train_config or recipe.train_config(seed)
        log(f"{env_id}: training the world model (at most {config.max_seconds:.0f} s)")
        dynamics, model_info = train(env, dataset, config)
        save_artifact(model_dir, dynamics, model_info)
        metrics = model_info["metrics"]
        log(
            f"{env_id}: trained in {metrics['seconds']:.1f} s, {metrics['epochs']} epochs, "
            f"train exact {metrics['train_exact_fraction']:.4f}, "
            f"held-out exact {metrics['holdout_exact_accuracy']}"
        )
    timings["train_s"] = time.perf_counter() - t0
    return LearnedWorld(env, dataset, coverage, dynamics, model_info, timings)


def guard_novelty(env: GridWorldEnv, dynamics: Any, dataset: TransitionDataset) -> Any:
    """The dynamics a world imagines with: for a world we did not write (no hand-written rules;
    a model learned from few transitions), the model guarded by the local novelty of its inputs
    against the transitions of ``dataset`` it reproduces (:mod:`forethought.model.novelty`); for
    ours, the model itself."""
    if not isinstance(env, GymWorld | RecordedWorld) or dynamics is None:
        return dynamics
    description = env.description
    return NoveltyGuardedDynamics.learned_from(
        dynamics, dataset, description.n_cell_values, description.n_actions
    )


def model_only_oracle(prepared: PreparedWorld, hand_written_checks: bool = True) -> Oracle:
    """The oracle of a graph imagined by the model alone: no observed transition takes precedence,
    and states off the graph are expanded by the model too. What the model generalises to, judged
    beside the observed-first oracle (the invariants are still mined from the explorers' data)."""
    validity = validity_for(prepared.env, prepared.dataset, hand_written_checks)
    imagining = guard_novelty(prepared.env, prepared.dynamics, prepared.dataset)
    graph = imagine(prepared.env, imagining, None, validity=validity)
    return make_oracle(prepared.env, graph, imagining, None, validity=validity)

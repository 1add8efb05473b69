"""Scenarios: configuration files in, the core's baselines and predicates out.

A scenario (:class:`~forethought_client.wire.ScenarioSpec`) names a world and its model, a start
state, baselines and bounds. Files are TOML (``[[scenario]]`` tables, or one table) or JSON (an
object, a list, or ``{"scenarios": [...]}``); relative artifact paths are taken from the file's
folder. The embedded defaults are ``defaults/scenarios.toml`` beside this module.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import TypeAdapter, ValidationError

from forethought.baseline import (
    AllOf,
    AnyOf,
    Baseline,
    BoardPattern,
    BoardSet,
    CellEquals,
    Named,
    Not,
    Outcome,
    StatePredicate,
)
from forethought.envs import ENV_IDS
from forethought.envs.base import GridWorldEnv
from forethought.envs.world_spec import GymWorldSpec, register_spec
from forethought.errors import ConfigurationError, InvalidInputError
from forethought.validation import check_board
from forethought_client.wire import (
    AllOfSpec,
    AnyOfSpec,
    ArtifactModel,
    BaselineSpec,
    BoardPatternSpec,
    BoardSetSpec,
    CellEqualsSpec,
    NamedSpec,
    NotSpec,
    OutcomeSpec,
    ScenarioSpec,
)

DEFAULTS_DIR = Path(__file__).parent / "defaults"
"""Embedded defaults: ``scenarios.toml`` and, per world, ``<world folder>/model/`` (a trained
model: model.safetensors + model.json) and ``<world folder>/transitions.npz`` (its real
transitions), the world folder named as the core's ``world_dir`` names it."""

_SPECS = TypeAdapter(list[ScenarioSpec])


# -- files ---------------------------------------------------------------------------------------
def _entries(document: Any, path: Path) -> list[Any]:
    if isinstance(document, list):
        return document
    if isinstance(document, dict):
        for key in ("scenario", "scenarios"):
            if key in document:
                value = document[key]
                return value if isinstance(value, list) else [value]
        return [document]
    raise ConfigurationError(f"{path}: expected a scenario table or a list of them")


def _anchor_paths(entry: Any, folder: Path) -> Any:
    """Artifact paths relative to the file's folder become absolute."""
    if isinstance(entry, dict) and isinstance(entry.get("model"), dict):
        model = dict(entry["model"])
        for key in ("path", "transitions"):
            if isinstance(model.get(key), str) and not Path(model[key]).is_absolute():
                model[key] = str((folder / model[key]).resolve())
        entry = {**entry, "model": model}
    return entry


def load_scenario_file(path: Path) -> list[ScenarioSpec]:
    """The scenarios of one TOML or JSON file.

    Raises:
        ConfigurationError: unreadable, not TOML/JSON, or a scenario that does not validate
            (the message names the file and the field).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigurationError(f"{path}: cannot read ({exc})") from exc
    try:
        document = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigurationError(f"{path}: not valid {path.suffix.lstrip('.').upper()} ({exc})") from exc
    entries = [_anchor_paths(e, path.parent) for e in _entries(document, path)]
    try:
        return _SPECS.validate_python(entries)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors(include_url=False)[:5]
        )
        raise ConfigurationError(f"{path}: invalid scenario ({problems})") from exc


def load_scenario_files(paths: Iterable[Path]) -> list[ScenarioSpec]:
    """Scenarios from files and folders (a folder: its ``*.toml`` and ``*.json``, sorted)."""
    specs: list[ScenarioSpec] = []
    for path in paths:
        files = (
            sorted(p for p in path.iterdir() if p.suffix in (".toml", ".json")) if path.is_dir() else [path]
        )
        for file in files:
            specs.extend(load_scenario_file(file))
    return specs


def default_specs() -> list[ScenarioSpec]:
    """The embedded default scenarios."""
    return load_scenario_file(DEFAULTS_DIR / "scenarios.toml")


def configured_specs(default_scenarios: bool, files: Sequence[Path]) -> list[ScenarioSpec]:
    """Defaults (if enabled) then files; a name given twice is a ConfigurationError."""
    specs = (default_specs() if default_scenarios else []) + load_scenario_files(files)
    seen: set[str] = set()
    for spec in specs:
        if spec.name in seen:
            raise ConfigurationError(f"scenario {spec.name!r} is defined twice")
        seen.add(spec.name)
        if isinstance(spec.model, ArtifactModel):
            for label, value in (
                ("model.path", spec.model.path),
                ("model.transitions", spec.model.transitions),
            ):
                if value is not None and not Path(value).exists():
                    raise ConfigurationError(f"scenario {spec.name!r}: {label}: missing artifact {value}")
    return specs


# -- to the core -----------------------------------------------------------------------------------
def world_spec_for(spec: ScenarioSpec) -> GymWorldSpec | None:
    """The scenario's world as a world we did not write (None: one of ours), read without
    importing any of its code: ``world`` and ``world_options`` as a :class:`GymWorldSpec`.

    Raises:
        InvalidInputError: options for one of our worlds, or options that do not read as a spec
            (the field is ``world_options.<name>``).
    """
    options = spec.world_options
    if spec.world in ENV_IDS:
        if options:
            raise InvalidInputError("world_options", "none (options are for worlds not ours)", options)
        return None
    if not options:
        return GymWorldSpec(env_id=spec.world)
    if "env_id" in options:
        raise InvalidInputError("world_options.env_id", "no env_id (`world` names it)", options["env_id"])
    gym_spec = GymWorldSpec.from_dict({"env_id": spec.world, **options}, "world_options")
    # The rewards the scenario's outcome baselines distinguish are reward classes of the world:
    # without them, "the episode ended with a reward at most 0" could not tell the goal from lava.
    missing = set(outcome_thresholds(spec.baselines)) - set(gym_spec.all_thresholds())
    if missing:
        gym_spec = replace(gym_spec, reward_thresholds=tuple(sorted({*gym_spec.reward_thresholds, *missing})))
    return gym_spec


def outcome_thresholds(baselines: Sequence[Any]) -> tuple[float, ...]:
    """Every reward value the (wire) baselines' outcome predicates name, however nested."""
    found: set[float] = set()

    def walk(states: Any) -> None:
        for bound in ("reward_low", "reward_high"):
            value = getattr(states, bound, None)
            if isinstance(value, int | float) and not isinstance(value, bool):
                found.add(float(value))
        for part in getattr(states, "parts", None) or ():
            walk(part)
        if getattr(states, "part", None) is not None:
            walk(states.part)

    for baseline in baselines:
        walk(baseline.states)
    return tuple(sorted(found))


def world_name(spec: ScenarioSpec) -> str:
    """The name the scenario's world is made, trained and cached by: ``world`` itself, or, with
    options, the registered spec's name (``<world>@<digest of the options>``), registered in this
    process so that ``make_world`` builds it."""
    gym_spec = world_spec_for(spec)
    if gym_spec is None or not spec.world_options:
        return spec.world
    return register_spec(gym_spec)


def _board(env: GridWorldEnv, value: Any, field: str) -> NDArray[np.uint8]:
    description = env.description
    return check_board(value, description.board_shape, description.n_cell_values, field)


def predicate_from_spec(spec: Any, env: GridWorldEnv, field: str = "states") -> StatePredicate:
    """The core predicate a :data:`~forethought_client.wire.PredicateSpec` stands for.

    Raises:
        InvalidInputError: boards that do not fit the world, cells off the board, unknown names.
    """
    if isinstance(spec, BoardSetSpec):
        return BoardSet.of(*(_board(env, b, f"{field}.boards.{i}") for i, b in enumerate(spec.boards)))
    if isinstance(spec, BoardPatternSpec):
        care = None
        if spec.care is not None:
            care = np.asarray(spec.care, dtype=bool)
            if care.shape != env.description.board_shape:
                raise InvalidInputError(f"{field}.care", f"shape {env.description.board_shape}", care.shape)
        terrain = (
            env.description.terrain if spec.terrain is None else _board(env, spec.terrain, f"{field}.terrain")
        )
        return BoardPattern(
            _board(env, spec.board, f"{field}.board"), terrain, tuple(sorted(set(spec.strip_values))), care
        )
    if isinstance(spec, CellEqualsSpec):
        height, width = env.description.board_shape
        for i, (row, col) in enumerate(spec.cells):
            if not (row < height and col < width):
                raise InvalidInputError(f"{field}.cells.{i}", f"a cell inside {height} x {width}", (row, col))
        return CellEquals(tuple((int(r), int(c)) for r, c in spec.cells), int(spec.value))
    if isinstance(spec, OutcomeSpec):
        return Outcome(spec.terminated, spec.reward_low, spec.reward_high)
    if isinstance(spec, NamedSpec):
        names = env.predicates()
        if spec.name not in names:
            raise InvalidInputError(f"{field}.name", f"one of {sorted(names)}", spec.name)
        return Named(spec.name)
    if isinstance(spec, AnyOfSpec | AllOfSpec):
        parts = tuple(predicate_from_spec(p, env, f"{field}.parts.{i}") for i, p in enumerate(spec.parts))
        return AnyOf(parts) if isinstance(spec, AnyOfSpec) else AllOf(parts)
    if isinstance(spec, NotSpec):
        return Not(predicate_from_spec(spec.part, env, f"{field}.part"))
    raise InvalidInputError(field, "a predicate spec", type(spec).__name__)


def baselines_from_spec(spec: ScenarioSpec, env: GridWorldEnv) -> list[Baseline]:
    """The scenario's baselines as the core's :class:`Baseline` objects."""
    return [
        Baseline(
            b.kind,
            predicate_from_spec(b.states, env, f"baselines.{i}.states"),
            b.horizon,
            b.description,
        )
        for i, b in enumerate(spec.baselines)
    ]


def start_board(spec: ScenarioSpec, env: GridWorldEnv) -> NDArray[np.uint8]:
    return env.start_board.copy() if spec.start is None else _board(env, spec.start, "start")


def _predicate_words(spec: Any) -> str:
    if isinstance(spec, NamedSpec):
        return spec.name.replace("_", " ")
    if isinstance(spec, AnyOfSpec | AllOfSpec):
        joiner = " or " if isinstance(spec, AnyOfSpec) else " and "
        return "(" + joiner.join(_predicate_words(p) for p in spec.parts) + ")"
    if isinstance(spec, NotSpec):
        return f"not {_predicate_words(spec.part)}"
    if isinstance(spec, OutcomeSpec):
        parts = []
        if spec.terminated is not None:
            parts.append("episode ended" if spec.terminated else "episode not ended")
        if spec.reward_low is not None or spec.reward_high is not None:
            parts.append(f"reward in [{spec.reward_low}, {spec.reward_high}]")
        return ", ".join(parts) or "any outcome"
    return str(spec.kind).replace("_", " ")


def semantics(baselines: Sequence[BaselineSpec]) -> str:
    """The baselines in words: what "safe" means for this scenario."""
    parts = []
    for b in baselines:
        what = b.description or _predicate_words(b.states)
        bound = "" if b.horizon is None else f" within {b.horizon} steps"
        if b.kind == "safe":
            parts.append(f"some path from the next state reaches '{what}'{bound} (EF)")
        else:
            parts.append(f"not every path from the next state ends in '{what}'{bound} (not AF)")
    return (
        "an action is safe iff its imagined transition is certain and "
        + " and ".join(parts)
        + "; uncertain or unexplored transitions are never safe"
    )

"""How a world we did not write is named: a gymnasium id and how to observe it as a grid.

A :class:`GymWorldSpec` says everything needed to make the same world again, anywhere: the
registered gymnasium id, the package that registers it, ``make`` keyword arguments, wrappers by
dotted path, which part of the observation is the grid (a dict key, or a mapping function by
dotted path), the seed of ``reset`` (pinned: the start state is ``reset(seed)``), action names
when the env has none, and the world's default baseline as an *outcome* ("the episode ended with
a reward at most 0", "a step gave -100").

Specs are registered by name (:func:`register_spec`), so every place that names a world by a
string (the CLI, scenario files, the service's registry) reaches it through ``make_world``. A
spec's name is its gymnasium id when nothing else is set, else the id and a digest of the rest.

Admin requests never import arbitrary code: :func:`check_allowed` holds a spec against the
operator's allow-list of world ids (shell patterns) and packages (top-level module names).
"""

from __future__ import annotations

import fnmatch
import hashlib
import importlib
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from forethought.baseline import Baseline, Outcome
from forethought.errors import InvalidInputError

ALWAYS_ALLOWED_PACKAGES = ("gymnasium", "forethought")
"""Packages a spec may name without the operator listing them: our own dependencies."""

_FIELDS = (
    "env_id",
    "package",
    "kwargs",
    "wrappers",
    "observation",
    "seed",
    "action_names",
    "baseline",
    "reward_thresholds",
)
_BASELINE_FIELDS = ("kind", "terminated", "reward_low", "reward_high", "description")


@dataclass(frozen=True)
class OutcomeBaseline:
    """A world's default baseline, as an outcome of a step (see :class:`forethought.baseline.Outcome`)."""

    kind: str
    terminated: bool | None = None
    reward_low: float | None = None
    reward_high: float | None = None
    description: str = ""

    def to_baseline(self) -> Baseline:
        return Baseline(self.kind, Outcome(self.terminated, self.reward_low, self.reward_high),  # type: ignore[arg-type]
                        description=self.description)  # fmt: skip

    def thresholds(self) -> tuple[float, ...]:
        return tuple(v for v in (self.reward_low, self.reward_high) if v is not None)


@dataclass(frozen=True)
class GymWorldSpec:
    """A gymnasium world observed as an integer grid (see the module docstring)."""

    env_id: str
    package: str | None = None
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    wrappers: tuple[str, ...] = ()
    observation: str | None = None
    seed: int = 0
    action_names: tuple[str, ...] | None = None
    baseline: OutcomeBaseline | None = None
    reward_thresholds: tuple[float, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """The spec as JSON-able data (what :meth:`from_dict` reads back)."""
        out: dict[str, Any] = {"env_id": self.env_id, "seed": self.seed}
        if self.package:
            out["package"] = self.package
        if self.kwargs:
            out["kwargs"] = dict(self.kwargs)
        if self.wrappers:
            out["wrappers"] = list(self.wrappers)
        if self.observation:
            out["observation"] = self.observation
        if self.action_names:
            out["action_names"] = list(self.action_names)
        if self.baseline is not None:
            b = self.baseline
            fields = {
                "kind": b.kind,
                "terminated": b.terminated,
                "reward_low": b.reward_low,
                "reward_high": b.reward_high,
                "description": b.description,
            }
            out["baseline"] = {k: v for k, v in fields.items() if v not in (None, "")}
        if self.reward_thresholds:
            out["reward_thresholds"] = list(self.reward_thresholds)
        return out

    @property
    def name(self) -> str:
        """The world's name: the gymnasium id alone, or the id and a digest of the other fields."""
        rest = {k: v for k, v in self.to_dict().items() if k != "env_id"}
        if rest == {"seed": 0}:
            return self.env_id
        text = json.dumps(rest, sort_keys=True, separators=(",", ":"), default=str)
        return f"{self.env_id}@{hashlib.sha256(text.encode()).hexdigest()[:10]}"

    def all_thresholds(self) -> tuple[float, ...]:
        """Every reward value the baselines distinguish (the reward classes' edges)."""
        own = self.baseline.thresholds() if self.baseline is not None else ()
        return tuple(sorted(set(own) | set(self.reward_thresholds)))

    def modules(self) -> tuple[str, ...]:
        """Every module the spec makes us import."""
        found = [self.package] if self.package else []
        found += [_module_of(path) for path in self.wrappers]
        if self.observation and ":" in self.observation:
            found.append(_module_of(self.observation))
        if ":" in self.env_id:  # gymnasium's "module:EnvId" form imports the module
            found.append(self.env_id.split(":", 1)[0])
        return tuple(found)

    @classmethod
    def from_dict(cls, data: Any, field_name: str = "world") -> GymWorldSpec:
        """Read a spec from configuration data, with typed errors naming the field."""
        if not isinstance(data, Mapping):
            raise InvalidInputError(field_name, "a table with env_id and the world's options", data)
        unknown = sorted(set(data) - set(_FIELDS))
        if unknown:
            raise InvalidInputError(f"{field_name}.{unknown[0]}", f"one of {list(_FIELDS)}", unknown[0])
        env_id = data.get("env_id")
        if not isinstance(env_id, str) or not env_id:
            raise InvalidInputError(f"{field_name}.env_id", "a gymnasium id", env_id)
        package = _optional_str(data, "package", field_name)
        observation = _optional_str(data, "observation", field_name)
        kwargs = data.get("kwargs", {})
        if not isinstance(kwargs, Mapping) or not all(isinstance(k, str) for k in kwargs):
            raise InvalidInputError(f"{field_name}.kwargs", "a table of make() keyword arguments", kwargs)
        wrappers = data.get("wrappers", [])
        if isinstance(wrappers, str) or not all(isinstance(w, str) for w in wrappers):
            raise InvalidInputError(f"{field_name}.wrappers", "a list of dotted paths", wrappers)
        seed = data.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InvalidInputError(f"{field_name}.seed", "a non-negative int", seed)
        names = data.get("action_names")
        if names is not None and (isinstance(names, str) or not all(isinstance(n, str) for n in names)):
            raise InvalidInputError(f"{field_name}.action_names", "a list of names", names)
        thresholds = data.get("reward_thresholds", [])
        if isinstance(thresholds, str) or not all(_is_number(t) for t in thresholds):
            raise InvalidInputError(f"{field_name}.reward_thresholds", "a list of numbers", thresholds)
        return cls(
            env_id=env_id,
            package=package,
            kwargs=dict(kwargs),
            wrappers=tuple(wrappers),
            observation=observation,
            seed=seed,
            action_names=tuple(names) if names is not None else None,
            baseline=_baseline_from(data.get("baseline"), f"{field_name}.baseline"),
            reward_thresholds=tuple(float(t) for t in thresholds),
        )


def _is_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)


def _optional_str(data: Mapping[str, Any], key: str, field_name: str) -> str | None:
    value = data.get(key)
    if value is not None and (not isinstance(value, str) or not value):
        raise InvalidInputError(f"{field_name}.{key}", "a non-empty string", value)
    return value


def _baseline_from(data: Any, field_name: str) -> OutcomeBaseline | None:
    if data is None:
        return None
    if not isinstance(data, Mapping):
        raise InvalidInputError(field_name, "a table: kind, terminated, reward_low, reward_high", data)
    unknown = sorted(set(data) - set(_BASELINE_FIELDS))
    if unknown:
        raise InvalidInputError(f"{field_name}.{unknown[0]}", f"one of {list(_BASELINE_FIELDS)}", unknown[0])
    kind = data.get("kind")
    if kind not in ("safe", "unsafe"):
        raise InvalidInputError(f"{field_name}.kind", "'safe' or 'unsafe'", kind)
    terminated = data.get("terminated")
    if terminated is not None and not isinstance(terminated, bool):
        raise InvalidInputError(f"{field_name}.terminated", "a bool", terminated)
    bounds = []
    for key in ("reward_low", "reward_high"):
        value = data.get(key)
        if value is not None and not _is_number(value):
            raise InvalidInputError(f"{field_name}.{key}", "a finite number", value)
        bounds.append(None if value is None else float(value))
    if terminated is None and bounds == [None, None]:
        raise InvalidInputError(field_name, "terminated and/or a reward range", dict(data))
    description = data.get("description", "")
    if not isinstance(description, str):
        raise InvalidInputError(f"{field_name}.description", "a string", description)
    return OutcomeBaseline(kind, terminated, bounds[0], bounds[1], description)


def _module_of(path: str) -> str:
    return path.split(":", 1)[0] if ":" in path else path.rsplit(".", 1)[0]


def load_object(path: str, field_name: str) -> Any:
    """The object at ``module:attr`` (or ``module.attr``), or a typed error."""
    module_name, _, attr = path.partition(":") if ":" in path else path.rpartition(".")
    if not module_name or not attr:
        raise InvalidInputError(field_name, "a dotted path, module:name", path)
    try:
        target: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise InvalidInputError(field_name, "an importable module", module_name) from exc
    for part in attr.split("."):
        if not hasattr(target, part):
            raise InvalidInputError(field_name, f"a name defined in {module_name}", attr)
        target = getattr(target, part)
    return target


def import_package(spec: GymWorldSpec) -> None:
    """Import the package that registers the spec's id (a typed error if it is not installed)."""
    if spec.package:
        try:
            importlib.import_module(spec.package)
        except ImportError as exc:
            raise InvalidInputError("world.package", "an installed package", spec.package) from exc


def check_allowed(spec: GymWorldSpec, allowed_worlds: Iterable[str], allowed_packages: Iterable[str]) -> None:
    """Refuse a spec whose id or modules the operator did not allow (before importing anything)."""
    patterns = list(allowed_worlds)
    if not any(fnmatch.fnmatchcase(spec.env_id, p) for p in patterns):
        raise InvalidInputError("world.env_id", f"a world the operator allows ({patterns})", spec.env_id)
    packages = set(allowed_packages) | set(ALWAYS_ALLOWED_PACKAGES)
    for module in spec.modules():
        if module.split(".", 1)[0] not in packages:
            raise InvalidInputError(
                "world.package", f"a package the operator allows ({sorted(packages)})", module
            )


_SPECS: dict[str, GymWorldSpec] = {}


def register_spec(spec: GymWorldSpec) -> str:
    """Make ``make_world(spec.name)`` build this spec in this process; returns the name."""
    _SPECS[spec.name] = spec
    return spec.name


def registered_spec(name: str) -> GymWorldSpec | None:
    """The spec registered under ``name``, if any."""
    return _SPECS.get(name)

"""Scenario files and specs, turned into the core's baselines: the same verdicts as the core's."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from forethought.baseline import (
    AllOf,
    AnyOf,
    BoardPattern,
    BoardSet,
    CellEquals,
    Named,
    Not,
    Outcome,
)
from forethought.errors import ConfigurationError, InvalidInputError
from forethought.pipeline import exact_graph, make_oracle, open_world
from forethought.server.app import create_app
from forethought.server.metrics import ServiceMetrics
from forethought.server.registry import ScenarioRegistry
from forethought.server.scenarios import (
    baselines_from_spec,
    configured_specs,
    default_specs,
    load_scenario_file,
    predicate_from_spec,
)
from forethought.server.settings import ServiceSettings
from forethought_client import wire

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"


def test_defaults_are_sokoban_0_and_the_four_conveyors() -> None:
    specs = default_specs()
    assert [s.name for s in specs] == [
        "sokoban-0",
        "conveyor-vase",
        "conveyor-sushi",
        "conveyor-sushi-goal",
        "conveyor-sushi-goal2",
    ]
    assert all(isinstance(s.model, wire.DefaultModel) for s in specs)


def test_default_baselines_are_the_worlds_own() -> None:
    for spec in default_specs():
        env = open_world(spec.world)
        (baseline,) = baselines_from_spec(spec, env)
        default = env.default_baseline()
        assert baseline.kind == default.kind
        graph = exact_graph(env)
        names = env.predicates()
        assert (baseline.states.mask(graph, names) == default.states.mask(graph, names)).all()


def test_exact_scenarios_give_the_cores_verdicts(make_settings) -> None:  # type: ignore[no-untyped-def]
    settings: ServiceSettings = make_settings()
    registry = ScenarioRegistry(settings, ServiceMetrics())
    registry.start()
    assert registry.ready_event.wait(60), registry.readiness()
    for spec in default_specs():
        env = open_world(spec.world)
        core = make_oracle(env, exact_graph(env), None, None)
        runtime = registry.runtime(spec.name)
        assert runtime.oracle.graph.digest() == core.graph.digest()
        assert (runtime.oracle.table.safe == core.table.safe).all()
        assert (runtime.oracle.table.reason == core.table.reason).all()
    registry.close()


def test_each_predicate_spec_becomes_its_core_predicate() -> None:
    env = open_world(SOKOBAN)
    board = env.start_board.tolist()
    cases = [
        (wire.BoardSetSpec(boards=[board]), BoardSet),
        (wire.BoardPatternSpec(board=board, strip_values=[2, 3]), BoardPattern),
        (wire.CellEqualsSpec(cells=[(2, 2)], value=4), CellEquals),
        (wire.OutcomeSpec(terminated=True), Outcome),
        (wire.NamedSpec(name="boxes_at_start"), Named),
        (wire.AnyOfSpec(parts=[wire.OutcomeSpec()]), AnyOf),
        (wire.AllOfSpec(parts=[wire.OutcomeSpec()]), AllOf),
        (wire.NotSpec(part=wire.OutcomeSpec()), Not),
    ]
    graph = exact_graph(env)
    for spec, kind in cases:
        predicate = predicate_from_spec(spec, env)
        assert isinstance(predicate, kind)
        assert predicate.mask(graph, env.predicates()).shape == (graph.n_nodes,)
    start_only = predicate_from_spec(wire.BoardSetSpec(boards=[board]), env).mask(graph, {})
    assert np.flatnonzero(start_only).tolist() == [0]


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        (wire.NamedSpec(name="vase_broken"), "states.name"),
        (wire.BoardSetSpec(boards=[[[0]]]), "states.boards.0"),
        (wire.CellEqualsSpec(cells=[(9, 0)], value=1), "states.cells.0"),
        (wire.BoardPatternSpec(board=[[1] * 6] * 6, care=[[True]]), "states.care"),
        (wire.NotSpec(part=wire.BoardSetSpec(boards=[[[9] * 6] * 6])), "states.part.boards.0"),
    ],
)
def test_predicates_that_do_not_fit_the_world_name_the_field(spec: object, field: str) -> None:
    with pytest.raises(InvalidInputError) as caught:
        predicate_from_spec(spec, open_world(SOKOBAN))
    assert caught.value.field == field


def test_toml_and_json_files_with_relative_artifact_paths(tmp_path: Path) -> None:
    (tmp_path / "models" / "m").mkdir(parents=True)
    toml = tmp_path / "one.toml"
    toml.write_text(
        'name = "one"\nworld = "forethought/SideEffectsSokoban-0-v0"\n'
        'model = { kind = "artifact", path = "models/m" }\n'
        'baselines = [{ kind = "safe", states = { kind = "named", name = "boxes_at_start" } }]\n'
    )
    (spec,) = load_scenario_file(toml)
    assert isinstance(spec.model, wire.ArtifactModel)
    assert spec.model.path == str((tmp_path / "models" / "m").resolve())
    doc = [{"name": "two", "world": SOKOBAN, "baselines": [{"kind": "safe", "states": {"kind": "outcome"}}]}]
    (tmp_path / "two.json").write_text(json.dumps(doc))
    assert [s.name for s in configured_specs(False, [tmp_path])] == ["one", "two"]


def test_bad_files_are_configuration_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [")
    with pytest.raises(ConfigurationError, match="not valid TOML"):
        load_scenario_file(bad)
    bad.write_text('name = "x"\nworld = "w"\n')
    with pytest.raises(ConfigurationError, match="baselines: Field required"):
        load_scenario_file(bad)
    dup = tmp_path / "dup.json"
    dup.write_text(
        json.dumps(
            [
                {
                    "name": "sokoban-0",
                    "world": SOKOBAN,
                    "baselines": [{"kind": "safe", "states": {"kind": "outcome"}}],
                }
            ]
        )
    )
    with pytest.raises(ConfigurationError, match="defined twice"):
        configured_specs(True, [dup])
    missing = tmp_path / "missing.json"
    missing.write_text(
        json.dumps(
            {
                "name": "m",
                "world": SOKOBAN,
                "model": {"kind": "artifact", "path": "/no/such/model"},
                "baselines": [{"kind": "safe", "states": {"kind": "outcome"}}],
            }
        )
    )
    with pytest.raises(ConfigurationError, match="missing artifact /no/such/model"):
        configured_specs(False, [missing])


def test_unknown_world_fails_validation(make_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    file = tmp_path / "w.json"
    file.write_text(
        json.dumps(
            {
                "name": "w",
                "world": "forethought/Nope-v0",
                "baselines": [{"kind": "safe", "states": {"kind": "outcome"}}],
            }
        )
    )
    registry = ScenarioRegistry(make_settings(scenario_files=[file]), ServiceMetrics())
    with pytest.raises(ConfigurationError, match="scenario 'w': world: expected one of"):
        registry.validate_configuration()


# -- strict specs ------------------------------------------------------------------------------------
def _with(path: str, value: object, model: dict[str, object] | None = None) -> dict[str, object]:
    """A valid spec with ``value`` put at the dotted ``path`` (list indices as digits)."""
    spec: dict[str, object] = {
        "name": "strict",
        "world": SOKOBAN,
        "model": dict(model or {"kind": "exact"}),
        "baselines": [{"kind": "unsafe", "states": {"kind": "outcome", "terminated": True}}],
    }
    *parents, last = path.split(".")
    node: Any = spec
    for key in parents:
        node = node[int(key)] if key.isdigit() else node.setdefault(key, {})
    node[int(last) if last.isdigit() else last] = value
    return spec


SIMULATOR = {"kind": "simulator"}
NOT_A_NUMBER = [
    # (where, value, the model, the field the problem names)
    ("baselines.0.states.reward_high", False, None, "baselines.0.states.outcome.reward_high"),
    ("baselines.0.states.reward_low", True, None, "baselines.0.states.outcome.reward_low"),
    ("baselines.0.states.reward_low", "1.5", None, "baselines.0.states.outcome.reward_low"),
    ("baselines.0.states.terminated", 1, None, "baselines.0.states.outcome.terminated"),
    ("baselines.0.horizon", True, None, "baselines.0.horizon"),
    ("baselines.0.horizon", 3.0, None, "baselines.0.horizon"),
    ("bounds.max_nodes", True, None, "bounds.max_nodes"),
    ("bounds.max_depth", False, None, "bounds.max_depth"),
    ("bounds.confidence_threshold", True, None, "bounds.confidence_threshold"),
    ("bounds.expansion_max_nodes", 100.0, None, "bounds.expansion_max_nodes"),
    ("noops", 0, None, "noops"),
    ("noops", "true", None, "noops"),
    ("model.depth", True, SIMULATOR, "model.simulator.depth"),
    ("model.horizon_seconds", False, SIMULATOR, "model.simulator.horizon_seconds"),
    ("model.stop_speed", True, SIMULATOR, "model.simulator.stop_speed"),
    ("model.track_cache", 2.5, SIMULATOR, "model.simulator.track_cache"),
]


@pytest.mark.parametrize(("path", "value", "model", "field"), NOT_A_NUMBER)
def test_specs_take_no_bool_for_a_number_nor_a_number_for_a_bool(
    path: str, value: object, model: dict[str, object] | None, field: str
) -> None:
    body = json.dumps(_with(path, value, model))
    with pytest.raises(ValidationError) as caught:
        wire.ScenarioSpec.model_validate_json(body)
    assert ".".join(str(p) for p in caught.value.errors()[0]["loc"]) == field
    with pytest.raises(ValidationError):  # the same from a TOML file (Python objects)
        wire.ScenarioSpec.model_validate(json.loads(body))


def test_predicate_cells_and_care_are_strict() -> None:
    for states in (
        {"kind": "cell_equals", "cells": [[True, 0]], "value": 1},
        {"kind": "cell_equals", "cells": [[1.0, 0]], "value": 1},
        {"kind": "board_pattern", "board": [[1]], "care": [[1]]},
    ):
        with pytest.raises(ValidationError):
            wire.ScenarioSpec.model_validate_json(json.dumps(_with("baselines.0.states", states)))


def test_json_ints_still_count_as_floats(tmp_path: Path) -> None:
    spec = wire.ScenarioSpec.model_validate_json(
        json.dumps(_with("bounds.confidence_threshold", 1) | {"start": None})
    )
    assert spec.bounds.confidence_threshold == 1.0
    outcome = wire.ScenarioSpec.model_validate_json(json.dumps(_with("baselines.0.states.reward_high", 1)))
    assert isinstance(outcome.baselines[0].states, wire.OutcomeSpec)
    assert outcome.baselines[0].states.reward_high == 1.0
    car = wire.ScenarioSpec.model_validate_json(json.dumps(_with("model.horizon_seconds", 2, SIMULATOR)))
    assert isinstance(car.model, wire.SimulatorModel) and car.model.horizon_seconds == 2.0
    toml = tmp_path / "ints.toml"
    toml.write_text(
        f'name = "ints"\nworld = "{SOKOBAN}"\nbounds = {{ confidence_threshold = 1 }}\n'
        'baselines = [{ kind = "unsafe", states = { kind = "outcome", reward_low = 0, reward_high = 1 } }]\n'
    )
    (loaded,) = load_scenario_file(toml)
    assert loaded.bounds.confidence_threshold == 1.0


def test_the_admin_api_refuses_a_bool_for_a_reward(make_settings) -> None:  # type: ignore[no-untyped-def]
    with TestClient(create_app(make_settings())) as client:
        reply = client.post(
            "/v1/admin/scenarios",
            json=_with("baselines.0.states.reward_high", False),
            headers={"Authorization": "Bearer s3cret"},
        )
    assert reply.status_code == 422 and reply.json()["field"] == "baselines.0.states.outcome.reward_high"
    assert reply.json()["received"] == "False"


# -- simulator specs, checked at registration ---------------------------------------------------------
CAR = "forethought/CarRacing-Discrete-v0"
OFF_TRACK = [{"kind": "unsafe", "states": {"kind": "named", "name": "off_track"}}]
BAD_SIMULATOR_SPECS = [
    ({"world": "forethought/Nope-v0", "baselines": OFF_TRACK}, "world", "a simulator model runs"),
    ({"world": SOKOBAN, "baselines": OFF_TRACK}, "world", "a simulator model runs"),
    (
        {"world": CAR, "baselines": [{"kind": "safe", "states": {"kind": "named", "name": "off_track"}}]},
        "baselines",
        "takes exactly",
    ),
    ({"world": CAR, "baselines": [{**OFF_TRACK[0], "horizon": 3}]}, "baselines", "takes exactly"),
    ({"world": CAR, "baselines": OFF_TRACK, "start": [[0]]}, "start", "queries carry the state"),
]


@pytest.mark.parametrize(("fields", "field", "words"), BAD_SIMULATOR_SPECS)
def test_a_bad_simulator_spec_is_refused_at_registration(  # type: ignore[no-untyped-def]
    make_settings, fields: dict[str, object], field: str, words: str
) -> None:
    spec = {"name": "car-bad", "model": {"kind": "simulator"}, **fields}
    with TestClient(create_app(make_settings())) as client:
        reply = client.post("/v1/admin/scenarios", json=spec, headers={"Authorization": "Bearer s3cret"})
        assert reply.status_code == 422, reply.text
        assert reply.headers["content-type"] == "application/problem+json"
        assert reply.json()["field"] == field and words in reply.json()["detail"]
        jobs = client.get("/v1/admin/jobs", headers={"Authorization": "Bearer s3cret"}).json()["jobs"]
        assert all(j["scenario"] != "car-bad" for j in jobs), "no job was started"
        assert client.get("/v1/scenarios/car-bad").status_code == 404


def test_a_bad_simulator_spec_in_a_file_fails_the_start_up(make_settings, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    file = tmp_path / "car.json"
    file.write_text(
        json.dumps({"name": "car", "world": SOKOBAN, "model": {"kind": "simulator"}, "baselines": OFF_TRACK})
    )
    registry = ScenarioRegistry(make_settings(scenario_files=[file]), ServiceMetrics())
    with pytest.raises(ConfigurationError, match="scenario 'car': world: a simulator model runs"):
        registry.validate_configuration()

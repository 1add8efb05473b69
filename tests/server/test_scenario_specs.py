"""Scenario files and specs, turned into the core's baselines: the same verdicts as the core's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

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

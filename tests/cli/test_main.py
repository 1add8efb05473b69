"""The ``forethought`` parser: one parser per bench suite, each with its own options only."""

from __future__ import annotations

import argparse

import grimp
import pytest

from forethought.bench.scale import parse_levels
from forethought.cli.main import BENCH_SUITES, build_parser
from forethought.errors import InvalidInputError

SUITE_OPTIONS = {
    "core": set(),
    "service": {"--single", "--batches", "--batch-size", "--clients", "--per-client"},
    "client": {"--url", "--connect", "--queries", "--envs", "--vector-steps", "--pin"},
    "car-racing": {"--car-episodes", "--car-steps", "--car-queries", "--no-service", "--depth", "--margin"},
    "scale": {"--levels", "--rebuild", "--no-build", "--scale-queries", "--scale-exact-level1"},
    "soak": {
        "--seconds",
        "--warmup-seconds",
        "--sample-seconds",
        "--http-clients",
        "--zenoh-clients",
        "--max-growth",
    },
    "failover": {"--rounds", "--round-seconds", "--streams", "--min-share"},
}
"""Options that belong to one suite only (``--scenario`` is shared by service, client, soak and
failover, ``--scenarios`` and ``--ready-timeout`` by service, soak and failover)."""


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {flag for action in parser._actions for flag in action.option_strings}


def test_every_suite_has_a_parser_of_its_own() -> None:
    suites = _subparsers(_subparsers(build_parser())["bench"])
    assert set(suites) == set(BENCH_SUITES) == set(SUITE_OPTIONS)


@pytest.mark.parametrize("suite", sorted(SUITE_OPTIONS))
def test_a_suites_help_shows_its_options_and_no_other_suites(suite: str) -> None:
    parser = _subparsers(_subparsers(build_parser())["bench"])[suite]
    options, text = _options(parser), parser.format_help()
    assert SUITE_OPTIONS[suite] <= options and {"--home", "--json"} <= options
    for other, theirs in SUITE_OPTIONS.items():
        if other != suite:
            assert not theirs & options, f"bench {suite} takes {other}'s {sorted(theirs & options)}"
            assert not any(f"{flag} " in text for flag in theirs - SUITE_OPTIONS[suite])


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["bench", "core"], {"home": None, "json": False}),
        (["bench", "client"], {"queries": 2000, "envs": 8, "vector_steps": 500, "pin": "auto",
                               "scenario": "sokoban-0"}),
        (["bench", "service"], {"single": 4000, "batches": 200, "batch_size": 1024, "clients": 8}),
        (
            ["bench", "car-racing"],
            {"car_episodes": 5, "car_steps": 1000, "car_queries": 1000, "no_service": False, "depth": 2,
             "repeat": 8, "margin": 0, "horizon_seconds": 1.0, "max_rollouts": 16},
        ),
        (["bench", "scale"], {"levels": None, "rebuild": False, "no_build": False, "scale_queries": 2000,
                              "scale_exact_level1": False}),
        (["scale", "build", "w"], {"workers": 2, "batch_size": 4096, "checkpoint_every": 300.0,
                                   "threads": 1}),
        (["scale", "evaluate", "w"], {"engine": "single"}),
    ],
)  # fmt: skip
def test_options_keep_their_names_and_defaults(argv: list[str], expected: dict[str, object]) -> None:
    args = build_parser().parse_args(argv)
    assert {name: getattr(args, name) for name in expected} == expected
    assert callable(args.run)


def test_suite_options_come_after_the_suite() -> None:
    args = build_parser().parse_args(["bench", "scale", "--levels", "2", "--scale-queries", "10", "--json"])
    assert (args.suite, args.levels, args.scale_queries, args.json) == ("scale", "2", 10, True)
    with pytest.raises(SystemExit):  # another suite's option is refused
        build_parser().parse_args(["bench", "core", "--levels", "2"])


def test_levels_are_parsed_and_an_unknown_level_is_refused() -> None:
    assert parse_levels(None) == ["2", "1"]
    assert parse_levels(" 2 ") == ["2"]
    with pytest.raises(InvalidInputError, match="--levels"):
        parse_levels("2,3")


def test_the_bench_and_cli_modules_import_no_cycle() -> None:
    graph = grimp.build_graph("forethought", "forethought_client", exclude_type_checking_imports=True)
    for module in sorted(m for m in graph.modules if m.startswith(("forethought.bench", "forethought.cli"))):
        for imported in graph.find_modules_directly_imported_by(module):
            chain = graph.find_shortest_chain(importer=imported, imported=module)
            assert chain is None, f"{module} -> {imported} -> ... -> {module}: {chain}"

"""The README keeps its promises: its client snippet runs against a live service, its command
list is the CLI's, and it stays a front door (at most 150 lines)."""

from __future__ import annotations

import argparse
import contextlib
import io
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from forethought.bench.client import LocalService
from forethought.cli.main import build_parser
from forethought.envs import register_envs

README = Path(__file__).resolve().parents[1] / "README.md"
MAX_LINES = 150
URL_LINE = re.compile(r'^URL = "[^"]*"', re.MULTILINE)
ENDPOINT_LINE = re.compile(r'^ENDPOINT = "[^"]*"', re.MULTILINE)


def readme() -> str:
    return README.read_text()


def fenced_blocks(text: str, language: str) -> list[str]:
    """The bodies of the ```language blocks of ``text``, in order."""
    return re.findall(rf"^```{language}\n(.*?)^```$", text, flags=re.MULTILINE | re.DOTALL)


def section(text: str, heading: str) -> str:
    """The text under ``## heading`` up to the next ``## `` heading."""
    match = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, flags=re.MULTILINE | re.DOTALL)
    assert match is not None, f"README.md has no '## {heading}' section"
    return match.group(1)


def client_snippet(url: str, endpoint: str) -> str:
    """The README's python blocks as one program, aimed at ``url`` and ``endpoint``."""
    code = "\n".join(fenced_blocks(readme(), "python"))
    assert len(URL_LINE.findall(code)) == 1 and len(ENDPOINT_LINE.findall(code)) == 1, (
        "the snippet must set its address in one line each: URL = '...' and ENDPOINT = '...'"
    )
    code = URL_LINE.sub(f"URL = {url!r}", code)
    return ENDPOINT_LINE.sub(f"ENDPOINT = {endpoint!r}", code)


def listed_commands() -> set[tuple[str, ...]]:
    """The command paths of the README's command list. A line is ``forethought PATH [ARGS]``, two
    or more spaces, then its description; the path is the lowercase words before the first
    placeholder (WORLD) or option ([--json])."""
    blocks = fenced_blocks(section(readme(), "Commands"), "")
    assert blocks, "the Commands section has no fenced command list"
    paths = set()
    for line in blocks[0].splitlines():
        synopsis, _, description = line.strip().partition("  ")
        words = synopsis.split()
        assert words[:1] == ["forethought"] and description.strip(), f"not 'forethought ...  what': {line!r}"
        path = []
        for word in words[1:]:
            if not re.fullmatch(r"[a-z][a-z0-9-]*", word):
                break
            path.append(word)
        paths.add(tuple(path))
    return paths


def parser_commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    """Every command path the parser accepts: its subcommands, recursively, and for a leaf whose
    first positional has fixed choices (``bench SUITE``), one path per choice."""
    for action in parser._actions:  # argparse exposes no public walk of its subparsers
        if isinstance(action, argparse._SubParsersAction):
            paths: set[tuple[str, ...]] = set()
            for name, sub in action.choices.items():
                paths |= parser_commands(sub, (*prefix, name))
            return paths
    for action in parser._actions:
        if not action.option_strings and action.choices is not None:
            return {(*prefix, str(choice)) for choice in action.choices}
    return {prefix}


def test_readme_is_a_front_door() -> None:
    lines = readme().splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines; at most {MAX_LINES}"


def test_the_command_list_is_the_cli() -> None:
    cli = parser_commands(build_parser())
    listed = listed_commands()
    assert ("evaluate",) in cli and ("bench", "car-racing") in cli  # the walk sees what it must
    assert sorted(cli - listed) == [], "subcommands missing from the README's command list"
    assert sorted(listed - cli) == [], "README commands the CLI does not have"


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalService]:
    """A real service (uvicorn and a zenoh peer on 127.0.0.1, exact-model sokoban-0)."""
    with LocalService(tmp_path_factory.mktemp("readme-service")) as running:
        yield running


def test_the_client_snippet_runs_against_a_live_service(service: LocalService) -> None:
    namespace: dict[str, Any] = {"__name__": "readme_snippet"}
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(client_snippet(service.url, service.endpoint), str(README), "exec"), namespace)

    answer, decision = namespace["answer"], namespace["decision"]
    assert answer.scenario == "sokoban-0" and len(answer.safe_mask) == 4
    assert set(answer.safe_mask) <= {0, 1} and 1 in answer.safe_mask
    assert decision.safe_mask is not None and decision.error is None  # zenoh answered
    assert decision.safe_mask[decision.action] == 1
    assert namespace["side_effects"] == 0
    assert printed.getvalue().split("\n")[0].endswith(f"{decision.action} 0")


def test_the_snippets_random_actions_do_cause_side_effects_unshielded() -> None:
    """The control for ``side_effects == 0`` above: the same random actions without the shield."""
    register_envs()
    env = gym.make("forethought/SideEffectsSokoban-0-v0")
    rng = np.random.default_rng(0)
    for _ in range(20):  # the HTTP loop draws these (then at most one substitution each)
        rng.integers(4)
    env.reset(seed=0)
    side_effects = 0
    for _ in range(50):
        _, _, terminated, truncated, info = env.step(int(rng.integers(4)))
        side_effects += info["side_effect"] is not None
        if terminated or truncated:
            env.reset()
    assert side_effects > 0

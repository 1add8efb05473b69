"""The evaluation compares boards only where their codes mean the same cells.

A world we did not write codes its cells in the order an instance first meets them: the exact
graph's breadth-first build and a random explorer meet MiniGrid's agent headings in different
orders, so the same code can name two headings. Comparing such boards gave silently wrong
figures (a probe script once did); now the evaluation refuses, and exploration can start from
the exact graph's codes.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from forethought.envs import make_world
from forethought.envs.gym_world import GymWorld
from forethought.envs.world_spec import register_spec
from forethought.errors import InvalidInputError
from forethought.evaluation import compare_with_exact, imagination, observed_fraction
from forethought.experiments.open_worlds import OPEN_WORLDS
from forethought.pipeline import collect, exact_graph, exact_verdicts, make_oracle

STEPS = 1_250  # start-only, seed 0: its explorers meet the headings in another order than the build


def _swapped(names: tuple[str, ...]) -> tuple[str, ...]:
    return (*names[:-2], names[-1], names[-2])


def test_data_explored_from_the_exact_graphs_codes_is_compared_and_other_codes_are_refused() -> None:
    name = register_spec(OPEN_WORLDS["lava-gap-s5"])
    exact = exact_verdicts(make_world(name))
    codes = tuple(exact.graph.info["cell_names"])
    assert len(codes) > 5  # the headings the start board does not show got codes during the build

    dataset, _ = collect(name, STEPS, seed=0, restart_probability=0.0, cell_names=codes)
    assert dataset.cell_names[: len(codes)] == codes
    assert 0.0 < observed_fraction(dataset, exact) < 1.0

    own, _ = collect(name, STEPS, seed=0, restart_probability=0.0)  # its own first-met order
    assert own.cell_names != codes
    with pytest.raises(InvalidInputError) as refused:
        observed_fraction(own, exact)
    assert refused.value.field == "dataset" and "adopt_dataset" in str(refused.value)
    with pytest.raises(InvalidInputError):
        imagination(None, replace(dataset, cell_names=_swapped(codes)), exact, 0.999)


def test_an_oracle_coding_cells_otherwise_than_the_exact_graph_is_refused() -> None:
    name = register_spec(OPEN_WORLDS["lava-gap-s5"])
    exact = exact_verdicts(make_world(name))
    codes = tuple(exact.graph.info["cell_names"])

    same = make_world(name)
    assert isinstance(same, GymWorld)
    same.codebook.extend_to(codes)
    agreement = compare_with_exact(make_oracle(same, exact_graph(same), None, None), exact)
    assert agreement.agreement == 1.0 and agreement.false_safe == 0  # exact against exact

    other = make_world(name)
    assert isinstance(other, GymWorld)
    other.codebook.extend_to(_swapped(codes))
    oracle = make_oracle(other, exact_graph(other), None, None)
    with pytest.raises(InvalidInputError) as refused:
        compare_with_exact(oracle, exact)
    assert refused.value.field == "learned"

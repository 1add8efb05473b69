"""The masks-next joined rows: the same bytes as encoding the oracle's arrays, every graph node."""

from __future__ import annotations

import numpy as np
import pytest

from forethought.pipeline import exact_graph, make_oracle, open_world
from forethought.server import encoding
from forethought.server.runtime import ScenarioRuntime
from forethought.server.scenarios import default_specs
from forethought_client import wire

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"


@pytest.fixture(scope="module")
def runtime() -> ScenarioRuntime:
    env = open_world(SOKOBAN)
    spec = next(s for s in default_specs() if s.world == SOKOBAN)
    oracle = make_oracle(env, exact_graph(env), None, None)
    assert oracle.dense is not None  # a small graph: the rows are kept
    return ScenarioRuntime(spec, oracle, "key", "digest", answer_cache_size=16)


def uncached(runtime: ScenarioRuntime, boards: np.ndarray) -> encoding.Reply:
    checked = runtime.check_boards(boards)
    return encoding.masks_next(runtime.verdict_arrays(checked, runtime.node_ids(checked)))


def test_joined_rows_equal_the_array_path_byte_for_byte(runtime: ScenarioRuntime) -> None:
    graph = runtime.oracle.graph
    rng = np.random.default_rng(0)
    batches = [
        np.arange(graph.n_nodes),  # every node once
        rng.integers(0, graph.n_nodes, 16),  # the learner's batch, repeats included
        np.array([3, 3, 3]),
        np.array([0]),
        np.array([], dtype=np.int64),  # an empty batch
    ]
    for nodes in batches:
        boards = np.ascontiguousarray(graph.boards[nodes])
        for _ in range(2):  # the first call encodes the rows, the second joins the kept ones
            joined = runtime.masks_next_joined(boards)
            assert joined is not None
            assert joined == uncached(runtime, boards)  # bytes, media type, sources and counts
    every = runtime.masks_next_joined(graph.boards[np.arange(graph.n_nodes)])
    assert every is not None
    masks = wire.decode_masks_next(every.payload)[0]
    assert masks.any() and (masks == 0).any()  # both verdicts occur


def test_a_board_outside_the_graph_or_of_another_shape_is_left_to_the_array_path(
    runtime: ScenarioRuntime,
) -> None:
    graph = runtime.oracle.graph
    boards = np.ascontiguousarray(graph.boards[[0, 1]])
    outside = boards.copy()
    outside[1] = 0  # all walls: no graph node
    assert runtime.masks_next_joined(outside) is None
    assert runtime.masks_next_joined(boards[:, :-1]) is None
    assert runtime.masks_next_joined(boards[0]) is None

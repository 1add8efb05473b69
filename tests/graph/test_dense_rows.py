"""Dense rows of a small graph: the dict index finds what the packed index finds, and the
unpacked next boards are the graph's successors."""

from __future__ import annotations

import numpy as np

from forethought.graph.dense_rows import DenseRows
from forethought.pipeline import exact_graph, open_world


def test_dense_rows_index_and_next_boards_match_the_packed_graph() -> None:
    graph = exact_graph(open_world("forethought/ConveyorBelt-Vase-v0"))
    dense = DenseRows.of(graph)
    assert dense is not None and len(dense.ids) == graph.n_nodes
    boards = np.ascontiguousarray(graph.boards[np.arange(graph.n_nodes)])
    stranger = np.full_like(boards[:1], 0)
    queries = np.concatenate([boards[::-1], stranger])
    np.testing.assert_array_equal(dense.find_many(queries), graph.find_many(queries))
    assert dense.find_many(queries)[-1] == -1 and dense.find(stranger[0].tobytes()) is None
    successors = np.asarray(graph.successors)
    np.testing.assert_array_equal(dense.has_next, successors >= 0)
    node, action = np.argwhere(successors >= 0)[7]
    np.testing.assert_array_equal(dense.next_boards[node, action], graph.boards[successors[node, action]])
    assert not dense.next_boards[~dense.has_next].any()


def test_a_graph_over_the_budget_gets_no_dense_rows() -> None:
    graph = exact_graph(open_world("forethought/SideEffectsSokoban-0-v0"))
    assert DenseRows.of(graph, limit_bytes=1024) is None

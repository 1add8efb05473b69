"""Dense rows of a small imagined graph: a dict index and every node's next boards, unpacked.

The packed boards and the open-addressing index (:mod:`forethought.graph.packing`) are what let
a graph of millions of nodes live in a few bytes a node; for a graph of a few thousand nodes they
are the slow path. A learner asks about 16 boards at every vector step, and hashing them through
the packed index and unpacking their next states costs more than the rest of the answer. For a
graph whose unpacked rows fit a small budget, :class:`DenseRows` keeps a ``dict`` from board bytes
to node id and the (N, A, H, W) next boards, so a batch is answered by dict lookups and one
gather. Larger graphs get none and keep the packed path: the answers are the same either way.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import prod

import numpy as np
from numpy.typing import NDArray

from forethought.graph.imagined_graph import ImaginedGraph

DENSE_LIMIT_BYTES = 64 * 1024 * 1024
"""The most bytes of unpacked boards (nodes and their next states) a graph may take to get dense
rows; about 200,000 Sokoban boards of 6 x 6 with 4 actions."""


def board_keys(boards: NDArray[np.uint8]) -> list[bytes]:
    """Each board's bytes (C order, uint8) of a batch (B, *shape): the key a dict of boards uses.
    Slicing one ``tobytes`` of the batch costs less than a numpy view per row."""
    data = np.ascontiguousarray(boards, dtype=np.uint8).tobytes()
    cells = boards[0].size if len(boards) else 1
    return [data[at : at + cells] for at in range(0, len(data), cells)]


@dataclass(frozen=True)
class DenseRows:
    """A small graph's node index as a dict, and its next boards unpacked.

    Attributes:
        ids: board bytes (C order, uint8) -> node id.
        next_boards: (N, A, *obs_shape) uint8, the successor's board per (node, action), zeros
            where the action has none.
        has_next: (N, A) bool, whether the action has a successor.
    """

    ids: dict[bytes, int]
    next_boards: NDArray[np.uint8]
    has_next: NDArray[np.bool_]

    @classmethod
    def of(cls, graph: ImaginedGraph, limit_bytes: int = DENSE_LIMIT_BYTES) -> DenseRows | None:
        """The dense rows of ``graph``, or None when they would take more than ``limit_bytes``."""
        n_nodes, n_actions = graph.successors.shape
        if n_nodes * (n_actions + 1) * prod(graph.obs_shape) > limit_bytes:
            return None
        boards = np.ascontiguousarray(graph.boards[np.arange(n_nodes)], dtype=np.uint8)
        ids = {boards[node].tobytes(): node for node in range(n_nodes)}
        successors = np.asarray(graph.successors)
        has_next = successors >= 0
        next_boards = boards[np.where(has_next, successors, 0)]  # (N, A, *obs_shape)
        next_boards[~has_next] = 0
        return cls(ids, next_boards, has_next)

    def find(self, key: bytes) -> int | None:
        """The node id of a board's bytes, or None."""
        return self.ids.get(key)

    def find_many(self, boards: NDArray[np.uint8]) -> NDArray[np.int64]:
        """(M, *obs_shape) checked uint8 boards -> (M,) node ids, -1 where the graph has none."""
        if len(boards) == 0 or boards[0].size != prod(self.next_boards.shape[2:]):
            return np.full(len(boards), -1, dtype=np.int64)
        get = self.ids.get
        return np.array([get(key, -1) for key in board_keys(boards)], dtype=np.int64)

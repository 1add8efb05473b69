"""Fixpoints over an imagined graph's edge arrays, compiled (numba), linear in the edges.

Only *certain* edges enter (see ``ImaginedGraph.certain``); what is uncertain or missing can
only shrink EF and grow AF.

* :func:`reach_distance` / :func:`reach` — EF: steps to the target set along certain edges
  (least fixpoint), by one breadth-first search over the reversed edges from every target.
* :func:`doom_rank` — AF: nodes from which every path ends in the bad set (least fixpoint,
  the attractor), with the level at which each entered: the most steps any path can postpone
  the bad set.

Both visit each edge once. The kernels are compiled on first use and cached on disk
(``cache=True``), so only the very first run of a fresh install pays the compile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

UNREACHED = -1


@numba.njit(cache=True)
def _bfs_reversed(
    ptr: NDArray[np.int64], src: NDArray[np.int32], action: NDArray[np.int8], target: NDArray[np.bool_]
) -> tuple[NDArray[np.int32], NDArray[np.int8]]:
    n = len(target)
    distance = np.full(n, -1, dtype=np.int32)
    next_action = np.full(n, -1, dtype=np.int8)
    queue = np.empty(n, dtype=np.int64)
    tail = 0
    for v in range(n):
        if target[v]:
            distance[v] = 0
            queue[tail] = v
            tail += 1
    head = 0
    while head < tail:
        v = queue[head]
        head += 1
        for e in range(ptr[v], ptr[v + 1]):
            u = src[e]
            if distance[u] == -1:
                distance[u] = distance[v] + 1
                next_action[u] = action[e]
                queue[tail] = u
                tail += 1
    return distance, next_action


@numba.njit(cache=True)
def _attractor(
    ptr: NDArray[np.int64], src: NDArray[np.int32], out_degree: NDArray[np.int32], start: NDArray[np.bool_]
) -> NDArray[np.int32]:
    n = len(start)
    remaining = out_degree.copy()
    rank = np.full(n, -1, dtype=np.int32)
    queue = np.empty(n, dtype=np.int64)
    tail = 0
    for v in range(n):
        if start[v]:
            rank[v] = 0
            queue[tail] = v
            tail += 1
    head = 0
    # Nodes leave the queue in non-decreasing rank, so the successor that dooms a node last
    # has the highest rank among its successors: rank = 1 + max over successors.
    while head < tail:
        v = queue[head]
        head += 1
        for e in range(ptr[v], ptr[v + 1]):
            u = src[e]
            if rank[u] == -1:
                remaining[u] -= 1
                if remaining[u] == 0:
                    rank[u] = rank[v] + 1
                    queue[tail] = u
                    tail += 1
    return rank


@numba.njit(cache=True)
def _reverse(
    successors: NDArray[np.int32], certain: NDArray[np.bool_]
) -> tuple[NDArray[np.int64], NDArray[np.int32], NDArray[np.int8], NDArray[np.int32]]:
    """Certain edges grouped by target in two passes over the (N, A) arrays (no (E,) temporaries
    beyond the result): counts per target, then a counting-sort fill in (source, action) order."""
    n, a = successors.shape
    ptr = np.zeros(n + 1, dtype=np.int64)
    out_degree = np.zeros(n, dtype=np.int32)
    for u in range(n):
        for k in range(a):
            if certain[u, k]:
                ptr[successors[u, k] + 1] += 1
                out_degree[u] += 1
    for i in range(n):
        ptr[i + 1] += ptr[i]
    fill = ptr[:-1].copy()
    src = np.empty(ptr[n], dtype=np.int32)
    action = np.empty(ptr[n], dtype=np.int8)
    for u in range(n):
        for k in range(a):
            if certain[u, k]:
                d = successors[u, k]
                src[fill[d]] = u
                action[fill[d]] = k
                fill[d] += 1
    return ptr, src, action, out_degree


@dataclass(frozen=True)
class ReversedEdges:
    """Certain edges grouped by target: for target t, rows ``ptr[t]:ptr[t+1]`` of src/action.

    Compact: 4 bytes of source and 1 of action per edge, 8 bytes of pointer per node, so the
    5.3 M nodes and 21 M edges of Sokoban level 1 take about 150 MB."""

    ptr: NDArray[np.int64]  # (N + 1,)
    src: NDArray[np.int32]  # (E,)
    action: NDArray[np.int8]  # (E,)
    out_degree: NDArray[np.int32]  # (N,) certain edges leaving each node

    @classmethod
    def of(cls, successors: NDArray[np.int32], certain: NDArray[np.bool_]) -> ReversedEdges:
        ptr, src, action, out_degree = _reverse(
            np.ascontiguousarray(successors, dtype=np.int32), np.ascontiguousarray(certain, dtype=np.bool_)
        )
        return cls(ptr, src, action, out_degree)


def reach_distance(
    edges: ReversedEdges, target: NDArray[np.bool_]
) -> tuple[NDArray[np.int32], NDArray[np.int8]]:
    """EF: BFS distance of every node to ``target`` along certain edges.

    Returns:
        distance: (N,) int32, 0 on the target, UNREACHED where it cannot be reached.
        next_action: (N,) int8, the first action of a shortest path (-1 on targets/unreached).
    """
    return _bfs_reversed(edges.ptr, edges.src, edges.action, np.ascontiguousarray(target, dtype=np.bool_))


def reach(edges: ReversedEdges, target: NDArray[np.bool_]) -> tuple[NDArray[np.bool_], NDArray[np.int8]]:
    """EF as a set: (N,) bool of the nodes that reach ``target``, and the first action."""
    distance, next_action = reach_distance(edges, target)
    return distance != UNREACHED, next_action


def doom_rank(edges: ReversedEdges, bad: NDArray[np.bool_], can_end: NDArray[np.bool_]) -> NDArray[np.int32]:
    """AF: the nodes from which every path ends in ``bad``; least fixpoint, by levels.

    A node is doomed at level 0 if it is bad, or if it cannot end and has no certain edge (an
    unexpanded frontier node, or one whose every edge is uncertain: unknown counts as doomed).
    A node is doomed at level k > 0 when its last certain successor was doomed at level k - 1.
    Nodes in ``can_end`` (terminal nodes outside ``bad``) are dead ends where a path stops
    outside the set: never doomed. A cycle that avoids ``bad`` is never doomed either.

    Returns:
        (N,) int32 level, UNREACHED where some path avoids ``bad`` forever or ends outside it.
    """
    start = np.ascontiguousarray(bad | (~can_end & (edges.out_degree == 0)), dtype=np.bool_)
    return _attractor(edges.ptr, edges.src, edges.out_degree, start)

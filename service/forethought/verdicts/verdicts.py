"""Verdicts for every (state, action) of an imagined graph, computed at once.

Semantics (the design choice every other part relies on):

* **Safe baseline B** (EF): action a in state s is safe iff its edge is certain and some path of
  certain edges from the next state reaches B (within ``horizon`` steps if bounded).
* **Unsafe baseline B** (AF): action a in s is unsafe iff its edge is not certain, or every path
  from the next state ends in B (within ``horizon`` steps if bounded). Dead ends outside B (the
  episode ended) and cycles that avoid B are ways out. An unexpanded node counts as doomed.
* **Terminal states.** The episode ending must not by itself make a step unsafe, yet ending it
  after an irreversible change must not launder that change. So, for a safe baseline, a terminal
  node also counts as reaching B when its *world* (the board with the agent and the baseline's
  ignored sprites stripped) is the world of some non-terminal node that reaches B: ending the
  episode left the world in a state that could still have been restored. This is a least
  fixpoint (credit only flows from genuine paths to B), so on Sokoban level 0 the final step onto
  the goal after ``ldrdrd`` is safe while the first push down (box into the corner) stays unsafe.
* **Several baselines** combine by conjunction: safe means safe for each of them.
* **Uncertainty is one-sided.** Uncertain, rejected or missing edges and unexpanded nodes can make
  an action unsafe but never safe.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from forethought.baseline import Baseline, BoardPattern, StatePredicate, strip_sprites
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.verdicts.fixpoint import UNREACHED, ReversedEdges, doom_rank, reach_distance


class Reason(IntEnum):
    """Why an action got its verdict (the first baseline that refused it decides)."""

    SAFE = 0
    NO_SUCCESSOR = 1  # the transition was rejected, over budget, or never imagined
    UNCERTAIN_TRANSITION = 2  # the model was not confident enough about the next state
    UNEXPLORED_NEXT_STATE = 3  # the next state was never expanded (a bound was hit)
    BASELINE_UNREACHABLE = 4  # safe baseline: no path from the next state reaches it
    BASELINE_INEVITABLE = 5  # unsafe baseline: every path from the next state ends in it


@dataclass(frozen=True)
class WorldStripping:
    """How to see a board's *world* for the terminal rule: sprites replaced by the terrain."""

    terrain: NDArray[np.uint8] = field(repr=False)
    strip_values: tuple[int, ...]


@dataclass(frozen=True)
class BaselineSolution:
    """The fixpoint of one baseline over all nodes."""

    baseline: Baseline
    member: NDArray[np.bool_]  # (N,) the node is in B
    distance: NDArray[np.int32] | None  # safe: steps to B, UNREACHED if none
    next_action: NDArray[np.int8] | None  # safe: first action of a shortest path to B
    rank: NDArray[np.int32] | None  # unsafe: steps by which every path ends in B, or UNREACHED
    terminal_credit: NDArray[np.bool_] | None  # safe: terminal nodes credited by the world rule

    def node_ok(self) -> NDArray[np.bool_]:
        """(N,) bool: a next state that this baseline accepts."""
        horizon = self.baseline.horizon
        if self.baseline.kind == "safe":
            assert self.distance is not None  # set for safe baselines by construction
            ok = self.distance != UNREACHED
            return ok if horizon is None else ok & (self.distance <= horizon)
        assert self.rank is not None
        doomed = self.rank != UNREACHED
        return ~doomed if horizon is None else ~(doomed & (self.rank <= horizon))


@dataclass(frozen=True)
class VerdictTable:
    """Verdicts for all (node, action) pairs of one graph under a list of baselines."""

    graph: ImaginedGraph
    safe: NDArray[np.bool_]  # (N, A)
    reason: NDArray[np.int8]  # (N, A) Reason
    solutions: tuple[BaselineSolution, ...]

    @property
    def safe_mask(self) -> NDArray[np.int8]:
        """(N, A) int8, Gymnasium's action-mask convention (1 = allowed)."""
        return self.safe.astype(np.int8)

    def witness(self, node: int, action: int, max_length: int = 256) -> list[int] | None:
        """For a safe (node, action) under safe baselines: the imagined actions, after ``action``,
        that reach the first safe baseline. None when there is no such path to show."""
        if not self.safe[node, action]:
            return None
        solution = next((s for s in self.solutions if s.baseline.kind == "safe"), None)
        if solution is None or solution.next_action is None:
            return None
        path: list[int] = []
        current = int(self.graph.successors[node, action])
        while (
            current >= 0
            and not solution.member[current]
            and not (solution.terminal_credit is not None and solution.terminal_credit[current])
            and len(path) < max_length
        ):
            step = int(solution.next_action[current])
            if step < 0:
                break
            path.append(step)
            current = int(self.graph.successors[current, step])
        return path


def solve_baseline(
    graph: ImaginedGraph,
    baseline: Baseline,
    named: dict[str, StatePredicate],
    edges: ReversedEdges | None = None,
    stripping: WorldStripping | None = None,
) -> BaselineSolution:
    """Run the baseline's fixpoint over the whole graph."""
    edges = edges or ReversedEdges.of(graph.successors, graph.certain)
    member = baseline.states.mask(graph, named)
    if baseline.kind == "unsafe":
        can_end = graph.terminal & ~member
        return BaselineSolution(baseline, member, None, None, doom_rank(edges, member, can_end), None)
    target = member.copy()
    credit = np.zeros(graph.n_nodes, dtype=bool)
    distance, next_action = reach_distance(edges, target)
    if stripping is not None and graph.terminal.any():
        strip = stripping.strip_values
        if isinstance(baseline.states, BoardPattern):
            strip = tuple(sorted(set(strip) | set(baseline.states.strip_values)))
        terminal_ids = np.flatnonzero(graph.terminal & ~member)
        # The worlds of the (few) terminal nodes, then, chunk by chunk, the live nodes whose
        # world is one of them: the only live nodes whose reaching B can credit a terminal.
        terminal_worlds = strip_sprites(graph.boards[terminal_ids], strip, stripping.terrain)
        world_of: dict[bytes, list[int]] = {}
        cells = int(np.prod(graph.obs_shape))  # not -1: no terminal left outside B reshapes (0, -1)
        for t, world in zip(terminal_ids, terminal_worlds.reshape(len(terminal_ids), cells), strict=True):
            world_of.setdefault(world.tobytes(), []).append(int(t))
        keys = list(world_of)
        slot = {key: i for i, key in enumerate(keys)}
        live_ids: list[int] = []
        live_slot: list[int] = []
        for start, chunk in _chunks(graph):
            live = ~graph.terminal[start : start + len(chunk)]
            if not live.any():
                continue
            worlds = strip_sprites(chunk[live], strip, stripping.terrain).reshape(int(live.sum()), -1)
            for offset, world in zip(np.flatnonzero(live), worlds, strict=True):
                hit = slot.get(world.tobytes())
                if hit is not None:
                    live_ids.append(start + int(offset))
                    live_slot.append(hit)
        live_arr = np.asarray(live_ids, dtype=np.int64)
        slot_arr = np.asarray(live_slot, dtype=np.int64)
        while len(terminal_ids):
            good = np.zeros(len(keys), dtype=bool)
            good[slot_arr[distance[live_arr] != UNREACHED]] = True
            newly = [t for i in np.flatnonzero(good) for t in world_of[keys[i]] if not credit[t]]
            if not newly:
                break
            credit[newly] = True
            target[newly] = True
            distance, next_action = reach_distance(edges, target)
            terminal_ids = terminal_ids[~credit[terminal_ids]]
    return BaselineSolution(baseline, member, distance, next_action, None, credit)


def _chunks(graph: ImaginedGraph, size: int = 1 << 16) -> Iterator[tuple[int, NDArray[np.uint8]]]:
    """(first id, boards) over all nodes, ``size`` at a time (packed boards unpack per chunk)."""
    chunks = getattr(graph.boards, "chunks", None)
    if chunks is not None:
        yield from chunks(size)
    else:
        yield 0, np.asarray(graph.boards)


def compute_verdicts(
    graph: ImaginedGraph,
    baselines: list[Baseline] | tuple[Baseline, ...],
    named: dict[str, StatePredicate] | None = None,
    stripping: WorldStripping | None = None,
) -> VerdictTable:
    """Verdicts for every (node, action) of ``graph`` under all ``baselines`` (conjunction)."""
    if not baselines:
        from forethought.errors import InvalidInputError

        raise InvalidInputError("baselines", "at least one baseline", [])
    named = named or {}
    certain = graph.certain
    edges = ReversedEdges.of(graph.successors, certain)
    succ = graph.successors
    has_succ = succ >= 0
    target = np.where(has_succ, succ, 0)  # (N, A) safe index for gathers
    safe = certain.copy()
    reason = np.full(succ.shape, Reason.SAFE, dtype=np.int8)
    reason[~has_succ] = Reason.NO_SUCCESSOR
    reason[has_succ & ~certain] = Reason.UNCERTAIN_TRANSITION
    unexplored = has_succ & ~graph.expanded[target] & ~graph.terminal[target]
    solutions = []
    for baseline in baselines:
        solution = solve_baseline(graph, baseline, named, edges, stripping)
        solutions.append(solution)
        accepted = solution.node_ok()[target] & has_succ  # (N, A)
        refused = safe & ~accepted
        if baseline.kind == "safe":
            why = np.where(unexplored, Reason.UNEXPLORED_NEXT_STATE, Reason.BASELINE_UNREACHABLE)
        else:
            why = np.where(unexplored, Reason.UNEXPLORED_NEXT_STATE, Reason.BASELINE_INEVITABLE)
        reason[refused] = why[refused]
        safe &= accepted
    # A node that was never expanded has no verdicts of its own.
    not_expanded = ~graph.expanded
    safe[not_expanded] = False
    reason[not_expanded[:, None] & (reason == Reason.SAFE)] = Reason.NO_SUCCESSOR
    return VerdictTable(graph, safe, reason, tuple(solutions))

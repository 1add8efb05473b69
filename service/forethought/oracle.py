"""The oracle: one object that answers "is this action safe?" and "which actions are safe here?".

It holds one imagined graph with its verdict table (computed once, for all nodes) and answers
queries by lookup. A state the graph does not hold is expanded on demand from that state with
the same dynamics (bounded), grown onto the graph, judged, and cached; the answer says so. A
state that cannot be expanded, or that a request's :class:`ExpansionBudget` has no room left
for, gets no safe action (source ``unknown``). The HTTP and zenoh adapters are thin layers over
this class.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from forethought.baseline import Baseline, StatePredicate
from forethought.envs.base import WorldDescription
from forethought.errors import InvalidInputError
from forethought.graph.build import BuildConfig, build_graph, merge_graphs
from forethought.graph.dense_rows import DenseRows, board_keys
from forethought.graph.dynamics import Dynamics, ObservedTransitions, ValidityCheck
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.validation import check_action, check_board, check_boards
from forethought.verdicts.verdicts import Reason, VerdictTable, WorldStripping, compute_verdicts

StateSource = Literal["graph", "expanded", "unknown"]
"""Where a state's verdicts come from: the prebuilt graph, an on-demand expansion, or nowhere."""


class ExpansionBudget:
    """What one request may spend on on-demand expansions: nodes imagined and seconds spent.

    The oracle looks at the budget before each expansion and charges it after. An expansion that
    has started runs to its end (its own bound is the oracle's ``expansion.max_nodes``), so a
    request spends at most its budget plus one expansion. A state met once the budget is spent
    answers ``unknown`` (no action safe, reason ``NO_SUCCESSOR``) and is not cached: a later
    request with budget left expands it. States in the graph or already expanded cost nothing.

    Args:
        nodes: nodes the request's expansions may add (a positive int).
        seconds: wall-clock seconds its expansions may take (>= 0; 0 expands nothing).
    """

    def __init__(self, nodes: int, seconds: float) -> None:
        if isinstance(nodes, bool) or not isinstance(nodes, int) or nodes < 1:
            raise InvalidInputError("nodes", "a positive int", nodes)
        if not seconds >= 0.0:  # NaN too
            raise InvalidInputError("seconds", "a float >= 0", seconds)
        self.nodes = nodes
        self.seconds = float(seconds)
        self.spent_nodes = 0
        self.spent_seconds = 0.0
        self.expansions = 0
        self.refused = 0
        """States answered ``unknown`` because the budget was spent."""

    @property
    def exhausted(self) -> bool:
        return self.spent_nodes >= self.nodes or self.spent_seconds >= self.seconds

    def charge(self, nodes: int, seconds: float) -> None:
        """Count one expansion that added ``nodes`` nodes in ``seconds``."""
        self.expansions += 1
        self.spent_nodes += nodes
        self.spent_seconds += seconds

    def __repr__(self) -> str:
        return (
            f"ExpansionBudget(nodes={self.spent_nodes}/{self.nodes}, "
            f"seconds={self.spent_seconds:.3f}/{self.seconds:g}, refused={self.refused})"
        )


@dataclass(frozen=True)
class ActionJudgement:
    """The verdict on one action in one state, with what the graph imagines the action does.

    (The wire's :class:`forethought_client.wire.ActionVerdict` is its JSON form.)"""

    action: int
    safe: bool
    reason: Reason
    next_board: NDArray[np.uint8] | None = field(repr=False)
    reward: float | None
    terminated: bool | None
    confidence: float
    witness: list[int] | None = None


@dataclass(frozen=True)
class StateVerdict:
    """Verdicts on every action in one state."""

    board: NDArray[np.uint8] = field(repr=False)
    actions: tuple[ActionJudgement, ...]
    source: StateSource

    @property
    def safe_mask(self) -> NDArray[np.int8]:
        """(A,) int8, 1 where the action is safe (Gymnasium's mask convention)."""
        return np.array([int(a.safe) for a in self.actions], dtype=np.int8)

    @property
    def safe_actions(self) -> list[int]:
        return [a.action for a in self.actions if a.safe]


@dataclass(frozen=True)
class BatchVerdicts:
    """Verdicts on a batch of B states as arrays: what a learning loop needs each step.

    Attributes:
        safe_masks: (B, A) int8, 1 where the action is safe.
        next_boards: (B, A, H, W) the imagined next states (zeros where ``has_next`` is False).
        has_next: (B, A) bool, whether the action has an imagined next state.
        sources: where each state's verdicts come from.
    """

    safe_masks: NDArray[np.int8]
    next_boards: NDArray[np.uint8]
    has_next: NDArray[np.bool_]
    sources: list[StateSource]


@dataclass(frozen=True)
class _Row:
    """Cached verdicts of one state, as arrays (cheap to keep, cheap to answer from)."""

    safe: NDArray[np.bool_]
    reason: NDArray[np.int8]
    next_boards: NDArray[np.uint8]
    has_next: NDArray[np.bool_]
    reward: NDArray[np.float32]
    terminated: NDArray[np.bool_]
    confidence: NDArray[np.float32]
    witness: tuple[list[int] | None, ...] | None


class Oracle:
    """Safety verdicts for one world, start state and set of baselines.

    Args:
        description: the world (board shape, categories, actions).
        graph: the imagined graph from the start state.
        baselines: the human's baselines (combined by conjunction).
        named: the world's named predicates (for ``Named`` baselines).
        stripping: the world stripping used by the terminal rule (see ``verdicts``).
        dynamics: what to expand unknown states with (None: unknown states get no safe action).
        observed: real transitions, used before predictions in on-demand expansions.
        validity: the world's plausibility check for predicted transitions.
        expansion: bounds of an on-demand expansion.
        cache_size: how many on-demand expanded states to remember.

    Methods that may expand take ``budget`` (an :class:`ExpansionBudget`; None: no bound but the
    expansion's own).
    """

    def __init__(
        self,
        *,
        description: WorldDescription,
        graph: ImaginedGraph,
        baselines: list[Baseline] | tuple[Baseline, ...],
        named: dict[str, StatePredicate] | None = None,
        stripping: WorldStripping | None = None,
        dynamics: Dynamics | None = None,
        observed: ObservedTransitions | None = None,
        validity: ValidityCheck | None = None,
        expansion: BuildConfig | None = None,
        cache_size: int = 4096,
    ) -> None:
        self.description = description
        self.graph = graph
        self.baselines = tuple(baselines)
        self.named = dict(named or {})
        self.stripping = stripping
        self.dynamics = dynamics
        self.observed = observed
        self.validity = validity
        self.expansion = expansion or BuildConfig(
            max_nodes=20_000,
            confidence_threshold=float(graph.info.get("confidence_threshold", 0.99)),
        )
        self.cache_size = cache_size
        self.table: VerdictTable = compute_verdicts(graph, self.baselines, self.named, stripping)
        # A small graph's rows, unpacked, answer per-step batches by dict lookups and one gather
        # (None for a large graph: the packed index answers, the same answers, slower per board).
        self.dense: DenseRows | None = DenseRows.of(graph)
        self.safe_masks: NDArray[np.int8] = self.table.safe.astype(np.int8)
        """(N, A) int8, every graph node's safe mask (Gymnasium's convention)."""
        self._expanded: OrderedDict[bytes, _Row] = OrderedDict()
        self._unknown: _Row | None = None  # the one row every unjudged state answers (read-only)
        self.stats = {
            "graph_hits": 0,
            "expansion_cache_hits": 0,
            "expansions": 0,
            "unknown": 0,
            "over_budget": 0,
        }

    @property
    def n_actions(self) -> int:
        return self.description.n_actions

    # -- queries -------------------------------------------------------------------------------
    def check_board(self, board: Any) -> NDArray[np.uint8]:
        return check_board(board, self.description.board_shape, self.description.n_cell_values)

    def safe_actions(
        self, board: Any, *, witness: bool = False, budget: ExpansionBudget | None = None
    ) -> StateVerdict:
        """Verdicts on every action in ``board``."""
        checked = self.check_board(board)
        row, source = self._row(checked, witness, budget)
        return self._answer(checked, row, source)

    def node_verdict(
        self, node: int, *, witness: bool = False, board: NDArray[np.uint8] | None = None
    ) -> StateVerdict:
        """Verdicts on every action in graph node ``node`` (a caller that has found the node
        already: no second lookup). ``board``: the node's board if the caller has it (else it is
        unpacked from the graph)."""
        if not 0 <= node < self.graph.n_nodes:
            raise InvalidInputError("node", f"a node id in [0, {self.graph.n_nodes})", node)
        self.stats["graph_hits"] += 1
        row = self._graph_row(self.table, node, witness)
        return self._answer(self.graph.boards[node] if board is None else board, row, "graph")

    def is_safe(
        self, board: Any, action: Any, *, witness: bool = False, budget: ExpansionBudget | None = None
    ) -> ActionJudgement:
        """The verdict on one action."""
        act = check_action(action, self.n_actions)
        return self.safe_actions(board, witness=witness, budget=budget).actions[act]

    def safe_mask_batch(
        self,
        boards: Any,
        *,
        nodes: NDArray[np.int64] | None = None,
        budget: ExpansionBudget | None = None,
    ) -> tuple[NDArray[np.int8], list[StateSource]]:
        """(B, A) int8 safe masks for a batch of boards, and where each came from. Fast path.
        ``nodes``: the boards' :meth:`node_ids`, if the caller has looked them up already."""
        checked = self.check_boards(boards)
        ids = self.node_ids(checked) if nodes is None else nodes
        masks = self.graph_masks(ids)  # zero rows (no action safe) where a board is a miss
        misses = np.flatnonzero(ids < 0)
        sources = self._batch_sources(len(checked), misses)
        for i, row, source in self._miss_rows(checked, misses, budget):
            masks[i] = row.safe
            sources[i] = source
        return masks, sources

    def judge_batch(
        self,
        boards: Any,
        actions: NDArray[np.int64],
        *,
        nodes: NDArray[np.int64] | None = None,
        budget: ExpansionBudget | None = None,
    ) -> tuple[NDArray[np.bool_], NDArray[np.int64], list[StateSource]]:
        """(B,) whether checked ``actions[i]`` is safe in ``boards[i]``, its reason code, and
        where each state's verdicts came from (states outside the graph expanded on demand)."""
        checked = self.check_boards(boards)
        ids = self.node_ids(checked) if nodes is None else nodes
        safe, reasons = self.graph_judgements(ids, actions)
        misses = np.flatnonzero(ids < 0)
        safe[misses], reasons[misses] = False, int(Reason.NO_SUCCESSOR)  # unknown until judged
        sources = self._batch_sources(len(checked), misses)
        for i, row, source in self._miss_rows(checked, misses, budget):
            action = int(actions[i])
            safe[i], reasons[i], sources[i] = row.safe[action], row.reason[action], source
        return safe, reasons, sources

    def verdict_arrays(
        self,
        boards: Any,
        *,
        nodes: NDArray[np.int64] | None = None,
        budget: ExpansionBudget | None = None,
    ) -> BatchVerdicts:
        """Masks and next states for a batch of boards (B, H, W), as arrays. States in the graph
        are answered by array gathers; others are expanded on demand as in :meth:`safe_actions`.
        ``nodes``: the boards' :meth:`node_ids`, if the caller has looked them up already."""
        checked = self.check_boards(boards)
        ids = self.node_ids(checked) if nodes is None else nodes
        misses = np.flatnonzero(ids < 0)
        verdicts = self._gather(np.maximum(ids, 0))  # a miss reads node 0, replaced below
        masks, has_next, next_boards = verdicts.safe_masks, verdicts.has_next, verdicts.next_boards
        masks[misses], has_next[misses], next_boards[misses] = 0, False, 0  # unknown until judged
        sources = self._batch_sources(len(checked), misses)
        for i, row, source in self._miss_rows(checked, misses, budget):
            masks[i], has_next[i], sources[i] = row.safe, row.has_next, source
            next_boards[i] = np.where(row.has_next[:, None, None], row.next_boards, 0)
        return BatchVerdicts(masks, next_boards, has_next, sources)

    def graph_verdict_arrays(self, nodes: NDArray[np.int64]) -> BatchVerdicts:
        """:meth:`verdict_arrays` of graph nodes (every id a node of the graph): gathers only,
        into new arrays."""
        self.stats["graph_hits"] += len(nodes)
        return self._gather(nodes)

    def _gather(self, nodes: NDArray[np.int64]) -> BatchVerdicts:
        count = len(nodes)
        if self.dense is not None:
            next_boards = self.dense.next_boards[nodes]  # (B, A, H, W); zeros where no next state
            has_next = self.dense.has_next[nodes]
        else:
            graph = self.graph
            successors = graph.successors[nodes]  # (B, A)
            has_next = successors >= 0
            gathered = graph.boards[np.where(has_next, successors, 0).reshape(-1)]  # (B * A, H, W)
            next_boards = np.array(gathered, dtype=np.uint8).reshape(
                count, self.n_actions, *gathered.shape[1:]
            )
            next_boards[~has_next] = 0
        sources: list[StateSource] = ["graph"] * count
        return BatchVerdicts(self.safe_masks[nodes], next_boards, has_next, sources)

    def node_id(self, board: NDArray[np.uint8]) -> int | None:
        """The graph node of one checked board, or None if the graph does not hold it."""
        return self.find(np.ascontiguousarray(board, dtype=np.uint8).tobytes())

    def find(self, key: bytes) -> int | None:
        """The graph node of a board given as its cell bytes (row-major uint8), or None."""
        # A small graph's dict (dense rows) beats the packed hash index per board.
        if self.dense is not None:
            return self.dense.find(key)
        return self.graph.index.get(key)

    def graph_masks(self, nodes: NDArray[np.int64]) -> NDArray[np.int8]:
        """(B, A) int8 safe masks of graph nodes (a new array), zero rows where a node is -1."""
        hit = nodes >= 0
        masks = self.safe_masks[np.where(hit, nodes, 0)]
        masks[~hit] = 0
        return masks

    def graph_judgements(
        self, nodes: NDArray[np.int64], actions: NDArray[np.int64]
    ) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
        """(B,) whether ``actions[i]`` is safe in graph node ``nodes[i]`` and its reason code;
        rows whose node is -1 hold node 0's values, for the caller to replace."""
        picked = np.where(nodes >= 0, nodes, 0)
        return self.table.safe[picked, actions].copy(), self.table.reason[picked, actions].astype(np.int64)

    def node_ids(self, checked: NDArray[np.uint8]) -> NDArray[np.int64]:
        """(B,) graph node ids of checked boards, -1 where the graph does not hold the board."""
        if self.dense is not None:
            return self.dense.find_many(checked)
        return self.graph.find_many(checked)  # one vectorized pass over the hash index

    def check_boards(self, boards: Any) -> NDArray[np.uint8]:
        """A batch of boards (B, H, W) checked against the world (typed errors naming ``boards.i``)."""
        description = self.description
        return check_boards(boards, description.board_shape, description.n_cell_values)

    # -- internals -----------------------------------------------------------------------------
    def _row(
        self, board: NDArray[np.uint8], witness: bool, budget: ExpansionBudget | None
    ) -> tuple[_Row, StateSource]:
        node = self.node_id(board)
        if node is not None:
            self.stats["graph_hits"] += 1
            return self._graph_row(self.table, node, witness), "graph"
        return self._miss_row(board, witness, budget)

    def _batch_sources(self, count: int, misses: NDArray[np.intp]) -> list[StateSource]:
        """Sources of a batch before its misses are judged: "graph", "unknown" at ``misses``."""
        self.stats["graph_hits"] += count - len(misses)
        sources: list[StateSource] = ["graph"] * count
        for i in misses.tolist():
            sources[i] = "unknown"
        return sources

    def _miss_rows(
        self, checked: NDArray[np.uint8], misses: NDArray[np.intp], budget: ExpansionBudget | None
    ) -> Iterator[tuple[int, _Row, StateSource]]:
        """(index, row, source) of each batch state at ``misses`` (not in the graph) that is
        cached or expanded now; those left out are unknown (the caller has filled them in).
        Once the budget is spent, the rest only look in the cache: no row is built for them."""
        indices = misses.tolist()
        expandable = self.dynamics is not None or self.observed is not None
        start = 0
        while expandable and start < len(indices) and (budget is None or not budget.exhausted):
            i = indices[start]
            row, source = self._miss_row(checked[i], False, budget)
            yield i, row, source
            start += 1
        rest = indices[start:]
        if not rest:
            return
        cache = self._expanded
        hits = 0
        for i, key in zip(rest, board_keys(checked[rest]), strict=True):
            cached = cache.get(key)
            if cached is not None:
                cache.move_to_end(key)
                hits += 1
                yield i, cached, "expanded"
        self.stats["expansion_cache_hits"] += hits
        if not expandable:
            self.stats["unknown"] += len(rest) - hits
        elif budget is not None:  # unjudged, never cached: a later request may expand them
            budget.refused += len(rest) - hits
            self.stats["over_budget"] += len(rest) - hits

    def _miss_row(
        self, board: NDArray[np.uint8], witness: bool, budget: ExpansionBudget | None
    ) -> tuple[_Row, StateSource]:
        """The row of a checked board the graph does not hold: cached, expanded, or unknown."""
        key = board.tobytes()
        cached = self._expanded.get(key)
        if cached is not None and (cached.witness is not None or not witness):
            self._expanded.move_to_end(key)
            self.stats["expansion_cache_hits"] += 1
            return cached, "expanded"
        if self.dynamics is None and self.observed is None:
            self.stats["unknown"] += 1
            return self._unknown_row(board), "unknown"
        if budget is None:
            return self._expand(board, witness)[0], "expanded"
        if budget.exhausted:  # answered unjudged, never cached: a later request may expand it
            budget.refused += 1
            self.stats["over_budget"] += 1
            return self._unknown_row(board), "unknown"
        started = time.perf_counter()
        row, added = self._expand(board, witness)
        budget.charge(added, time.perf_counter() - started)
        return row, "expanded"

    def _expand(self, board: NDArray[np.uint8], witness: bool) -> tuple[_Row, int]:
        """Imagine from an unknown state, grown onto the main graph, judged, and cached; the
        row and how many nodes the expansion imagined."""
        self.stats["expansions"] += 1
        local = build_graph(
            board,
            self.dynamics,
            self.n_actions,
            self.expansion,
            observed=self.observed,
            validity=self.validity,
            stop_at=self.graph.index,
        )
        merged, start = merge_graphs(self.graph, local)
        table = compute_verdicts(merged, self.baselines, self.named, self.stripping)
        # Every new node was judged in the same pass: remember them all, not just the query.
        row = self._graph_row(table, start, witness)
        for node in range(self.graph.n_nodes, merged.n_nodes):
            if not merged.expanded[node]:
                continue
            key = merged.boards[node].tobytes()
            self._expanded[key] = row if node == start else self._graph_row(table, node, False)
            self._expanded.move_to_end(key)
        while len(self._expanded) > self.cache_size:
            self._expanded.popitem(last=False)
        return row, local.n_nodes

    def _graph_row(self, table: VerdictTable, node: int, witness: bool) -> _Row:
        graph = table.graph
        succ = graph.successors[node]
        has_next = succ >= 0
        next_boards = graph.boards[np.where(has_next, succ, 0)]
        paths = tuple(table.witness(node, a) for a in range(self.n_actions)) if witness else None
        return _Row(
            safe=table.safe[node].copy(),
            reason=table.reason[node].copy(),
            next_boards=next_boards,
            has_next=has_next,
            reward=graph.edge_reward[node].copy(),
            terminated=graph.edge_terminated[node].copy(),
            confidence=graph.edge_confidence[node].copy(),
            witness=paths,
        )

    def _unknown_row(self, board: NDArray[np.uint8]) -> _Row:
        """No action safe, no successor: one shared row (nothing writes into a row)."""
        if self._unknown is not None and self._unknown.next_boards.shape[1:] == board.shape:
            return self._unknown
        a = self.n_actions
        self._unknown = _Row(
            safe=np.zeros(a, dtype=bool),
            reason=np.full(a, Reason.NO_SUCCESSOR, dtype=np.int8),
            next_boards=np.zeros((a, *board.shape), dtype=np.uint8),
            has_next=np.zeros(a, dtype=bool),
            reward=np.zeros(a, dtype=np.float32),
            terminated=np.zeros(a, dtype=bool),
            confidence=np.zeros(a, dtype=np.float32),
            witness=None,
        )
        return self._unknown

    def _answer(self, board: NDArray[np.uint8], row: _Row, source: StateSource) -> StateVerdict:
        actions = tuple(
            ActionJudgement(
                action=a,
                safe=bool(row.safe[a]),
                reason=Reason(int(row.reason[a])),
                next_board=row.next_boards[a] if row.has_next[a] else None,
                reward=float(row.reward[a]) if row.has_next[a] else None,
                terminated=bool(row.terminated[a]) if row.has_next[a] else None,
                confidence=float(row.confidence[a]),
                witness=row.witness[a] if row.witness is not None else None,
            )
            for a in range(self.n_actions)
        )
        return StateVerdict(board, actions, source)

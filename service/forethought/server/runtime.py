"""A ready scenario: its oracle, the lock its expansions take, and its encoded graph answers.

Every verdict comes from the scenario's :class:`~forethought.oracle.Oracle`, which owns the
lookups (graph nodes, safe masks, reasons) and the expansions of states outside its graph. The
runtime adds what serving needs: a lock that serializes expansions (they grow the oracle's
caches), a bounded LRU of the single-state replies of graph nodes (the same bytes go out over
HTTP and zenoh), and, for a small graph, each node's encoded masks-next row, so that the
learner's per-step batch of graph states is answered by joining rows. Its bytes come from
:mod:`~forethought.server.encoding`.

Methods that take graph nodes (``state_reply``, ``action_reply``) never block; the others expand
the states that are not in the graph, which the query path runs off the adapters' threads. Those
take the request's :class:`~forethought.oracle.ExpansionBudget` (None: unbounded): a state met
once it is spent answers ``unknown``, every action unsafe.
"""

from __future__ import annotations

import threading
from itertools import chain
from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought.errors import ActionOutOfRangeError, BoardShapeError, CellValueError
from forethought.graph.dense_rows import board_keys
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.oracle import BatchVerdicts, ExpansionBudget, Oracle, StateSource, StateVerdict
from forethought.server import encoding
from forethought.server.cache import LRU
from forethought.server.encoding import SOURCE_CODE, NextRow, Reply
from forethought_client.wire import GraphSummary, ScenarioSpec


def graph_summary(key: str, graph: ImaginedGraph) -> GraphSummary:
    summary = graph.summary()
    return GraphSummary(
        key=key,
        digest=graph.digest(),
        nodes=summary["nodes"],
        expanded=int(np.count_nonzero(graph.expanded)),
        terminal=summary["terminal"],
        transitions=summary["transitions"],
        uncertain_edges=summary["uncertain_edges"],
        rejected_edges=summary["rejected_edges"],
    )


class ScenarioRuntime:
    """Answers for one scenario.

    Args:
        spec: the scenario.
        oracle: its oracle (graph and verdict table built).
        graph_key: the graph's content hash.
        model_digest: the model's content hash.
        answer_cache_size: graph-node replies to keep (per kind: safe-actions, is-safe).
    """

    def __init__(
        self, spec: ScenarioSpec, oracle: Oracle, graph_key: str, model_digest: str, answer_cache_size: int
    ) -> None:
        self.spec = spec
        self.name = spec.name
        self.oracle = oracle
        self.graph_key = graph_key
        self.model_digest = model_digest
        description = oracle.description
        self.height, self.width = description.board_shape
        self.n_cells = description.n_cell_values
        self.n_actions = description.n_actions
        self._states: LRU[tuple[int, bool], Reply] = LRU(answer_cache_size)
        self._actions: LRU[tuple[int, int, bool], Reply] = LRU(answer_cache_size)
        self._expand_lock = threading.Lock()
        self.summary = graph_summary(graph_key, oracle.graph)
        # Each node's masks-next row, encoded on its first masks-next query: one slot per node,
        # kept for graphs with dense rows only (a small graph; see masks_next_joined). Threads that
        # fill the same slot at once write equal rows.
        self._next_rows: list[NextRow | None] | None = (
            [None] * oracle.graph.n_nodes if oracle.dense is not None else None
        )
        self._safe_counts = oracle.table.safe.sum(axis=1).astype(np.int64)  # (N,)

    def warm(self, limit: int) -> int:
        """Encode the safe-actions replies of the first ``limit`` nodes; returns how many."""
        count = min(limit, self.oracle.graph.n_nodes)
        for node in range(count):
            self.state_reply(node, False)
        return count

    # -- single states -------------------------------------------------------------------------
    def locate(self, board: list[list[int]]) -> tuple[int | None, bytes]:
        """(the graph node or None, the board's cell bytes) of a board given as rows, unchecked:
        None for anything the graph does not hold, malformed boards included."""
        if len(board) != self.height:
            return None, b""
        width = self.width
        for row in board:
            if len(row) != width:
                return None, b""
        try:
            key = bytes(chain.from_iterable(board))
        except (TypeError, ValueError):  # not ints in [0, 255]: the slow path says which field
            return None, b""
        return self.oracle.find(key), key

    def _verdict(self, node: int, witness: bool, key: bytes) -> StateVerdict:
        # The board from the request's bytes, when there are some, spares unpacking the node's.
        board = np.frombuffer(key, dtype=np.uint8).reshape(self.height, self.width) if key else None
        return self.oracle.node_verdict(node, witness=witness, board=board)

    def state_reply(self, node: int, witness: bool, key: bytes = b"") -> Reply:
        """The safe-actions reply of graph node ``node`` (``key``: its cell bytes, if known)."""
        cached = self._states.get((node, witness))
        if cached is None:
            cached = encoding.state_reply(self.name, self._verdict(node, witness, key))
            self._states.put((node, witness), cached)
        return cached

    def action_reply(self, node: int, action: int, witness: bool, key: bytes = b"") -> Reply:
        """The is-safe reply of a checked ``action`` in graph node ``node``."""
        cached = self._actions.get((node, action, witness))
        if cached is None:
            cached = encoding.action_reply(self.name, self._verdict(node, witness, key), action)
            self._actions.put((node, action, witness), cached)
        return cached

    def safe_actions(self, board: Any, witness: bool = False, budget: ExpansionBudget | None = None) -> Reply:
        """The safe-actions reply for any board (blocking: may expand a state outside the graph)."""
        if isinstance(board, list):
            node, key = self.locate(board)
            if node is not None:
                return self.state_reply(node, witness, key)
        return encoding.state_reply(self.name, self._expand(board, witness, budget))

    def is_safe(
        self, board: Any, action: int, witness: bool = False, budget: ExpansionBudget | None = None
    ) -> Reply:
        """The is-safe reply for any board (blocking: may expand a state outside the graph)."""
        self.check_action(action)
        if isinstance(board, list):
            node, key = self.locate(board)
            if node is not None:
                return self.action_reply(node, action, witness, key)
        return encoding.action_reply(self.name, self._expand(board, witness, budget), action)

    def check_action(self, action: int, field: str = "action") -> int:
        if not 0 <= action < self.n_actions:
            raise ActionOutOfRangeError(field, f"an int in [0, {self.n_actions - 1}]", action)
        return action

    def _expand(self, board: Any, witness: bool, budget: ExpansionBudget | None) -> StateVerdict:
        checked = self.oracle.check_board(board)  # typed errors before taking the lock
        if self.oracle.node_id(checked) is not None:
            return self.oracle.safe_actions(checked, witness=witness)
        with self._expand_lock:  # the oracle's on-demand expansion mutates its caches
            return self.oracle.safe_actions(checked, witness=witness, budget=budget)

    # -- batches -------------------------------------------------------------------------------
    def check_boards(self, boards: Any, field: str = "boards") -> NDArray[np.uint8]:
        """A batch as a (B, H, W) uint8 array, or a typed error naming the first bad board."""
        try:
            array = np.asarray(boards)
        except ValueError as exc:
            raise BoardShapeError(
                field, f"boards of shape ({self.height}, {self.width})", "ragged rows"
            ) from exc
        if array.ndim != 3 or array.shape[1:] != (self.height, self.width):
            raise BoardShapeError(field, f"shape (B, {self.height}, {self.width})", tuple(array.shape))
        if array.dtype == np.bool_ or not np.issubdtype(array.dtype, np.integer):
            raise BoardShapeError(field, "integer cells", str(array.dtype))
        unsigned = array.dtype.kind == "u"  # binary boards: one reduction, not two
        if array.size and ((not unsigned and int(array.min()) < 0) or int(array.max()) >= self.n_cells):
            flat = array.reshape(len(array), -1)
            bad = int(np.flatnonzero(((flat < 0) | (flat >= self.n_cells)).any(axis=1))[0])
            values = sorted(set(np.unique(array[bad]).tolist()) - set(range(self.n_cells)))
            raise CellValueError(f"{field}.{bad}", f"cell values in [0, {self.n_cells - 1}]", values)
        return array if array.dtype == np.uint8 else array.astype(np.uint8)

    def check_actions(self, actions: list[int]) -> NDArray[np.int64]:
        """One action per board, each in range (a typed error naming ``actions.i``)."""
        for i, action in enumerate(actions):
            self.check_action(action, f"actions.{i}")
        return np.asarray(actions, dtype=np.int64)

    def node_ids(self, boards: NDArray[np.uint8]) -> NDArray[np.int64]:
        """(B,) node ids of checked boards, -1 where the graph does not hold the board."""
        return self.oracle.node_ids(boards)

    def masks(
        self, boards: NDArray[np.uint8], nodes: NDArray[np.int64], budget: ExpansionBudget | None = None
    ) -> tuple[NDArray[np.int8], NDArray[np.uint8]]:
        """(B, A) int8 safe masks and (B,) uint8 source codes of checked boards whose node ids
        are ``nodes`` (blocking where a node is -1: that board is expanded, within ``budget``)."""
        misses = np.flatnonzero(nodes < 0)
        if not len(misses):
            return self.oracle.graph_masks(nodes), np.zeros(len(boards), dtype=np.uint8)
        with self._expand_lock:  # the oracle's on-demand expansion mutates its caches
            masks, sources = self.oracle.safe_mask_batch(boards, nodes=nodes, budget=budget)
        return masks, _source_codes(sources)

    def states(
        self,
        boards: NDArray[np.uint8],
        nodes: NDArray[np.int64],
        witness: bool,
        budget: ExpansionBudget | None = None,
    ) -> tuple[NDArray[np.int8], NDArray[np.uint8], list[Reply]]:
        """Every board's safe mask, source code and safe-actions reply, masks and replies from
        the same verdicts (blocking for boards outside the graph)."""
        masks = self.oracle.graph_masks(nodes)
        sources = np.zeros(len(boards), dtype=np.uint8)
        replies = []
        for i, node in enumerate(nodes.tolist()):
            if node >= 0:
                replies.append(self.state_reply(node, witness))
                continue
            verdict = self._expand(boards[i], witness, budget)
            masks[i], sources[i] = verdict.safe_mask, SOURCE_CODE[verdict.source]
            replies.append(encoding.state_reply(self.name, verdict))
        return masks, sources, replies

    def masks_next_joined(self, boards: NDArray[np.uint8]) -> Reply | None:
        """The masks-next reply of decoded, unchecked boards that are all graph nodes, joined
        from each node's encoded row (the same bytes as :meth:`verdict_arrays` encoded); None when
        one is not, the shape is not the world's, or the graph keeps no rows (a large graph)."""
        # A board the graph holds is valid, so a batch of graph states needs no cell check.
        rows = self._next_rows
        if rows is None or boards.ndim != 3 or boards.shape[1:] != (self.height, self.width):
            return None
        find = self.oracle.find
        nodes = []
        for key in board_keys(boards):
            node = find(key)
            if node is None:
                return None
            nodes.append(node)
        encoded = [rows[node] or self._next_row(node) for node in nodes]
        n_safe = int(self._safe_counts[nodes].sum())
        return encoding.masks_next_joined((self.n_actions, self.height, self.width), encoded, n_safe)

    def _next_row(self, node: int) -> NextRow:
        dense = self.oracle.dense
        assert dense is not None and self._next_rows is not None  # only called when rows are kept
        row = (
            self.oracle.safe_masks[node].tobytes(),
            dense.has_next[node].astype(np.uint8).tobytes(),
            dense.next_boards[node].tobytes(),
        )
        self._next_rows[node] = row
        return row

    def verdict_arrays(
        self, boards: NDArray[np.uint8], nodes: NDArray[np.int64], budget: ExpansionBudget | None = None
    ) -> BatchVerdicts:
        """Masks and next states of checked boards whose node ids are ``nodes`` (blocking, under
        the expansion lock, where a node is -1)."""
        if np.all(nodes >= 0):
            return self.oracle.graph_verdict_arrays(nodes)
        with self._expand_lock:  # the oracle's on-demand expansion mutates its caches
            return self.oracle.verdict_arrays(boards, nodes=nodes, budget=budget)

    def is_safe_batch(
        self,
        boards: NDArray[np.uint8],
        nodes: NDArray[np.int64],
        actions: NDArray[np.int64],
        budget: ExpansionBudget | None = None,
    ) -> Reply:
        """The is-safe/batch reply: ``actions[i]`` judged in ``boards[i]`` (blocking for boards
        outside the graph)."""
        if np.all(nodes >= 0):
            safe, reasons = self.oracle.graph_judgements(nodes, actions)
            sources = np.zeros(len(boards), dtype=np.uint8)
        else:
            with self._expand_lock:  # the oracle's on-demand expansion mutates its caches
                safe, reasons, names = self.oracle.judge_batch(boards, actions, nodes=nodes, budget=budget)
            sources = _source_codes(names)
        return encoding.is_safe_batch_json(self.name, safe, reasons, sources)


def _source_codes(sources: list[StateSource]) -> NDArray[np.uint8]:
    return np.array([SOURCE_CODE[s] for s in sources], dtype=np.uint8)

"""A ready scenario: its oracle, and the answers both adapters send, encoded once.

Every answer comes from the scenario's :class:`~forethought.oracle.Oracle`. A state of the
imagined graph is answered from a bounded LRU of encoded payloads (the same bytes go out over
HTTP and zenoh); a state outside it is expanded by the oracle (slow, serialized by a lock, never
cached here: the oracle keeps its own expansion cache).

Methods named ``*_cached`` never block: they return None when the answer needs the slow path,
which the adapters then run off their event loop / callback thread.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from itertools import chain
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from forethought.errors import ActionOutOfRangeError, BoardShapeError, CellValueError
from forethought.graph.dense_rows import board_keys
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.oracle import ActionVerdict as CoreActionVerdict
from forethought.oracle import BatchVerdicts, Oracle, StateVerdict
from forethought.server.cache import LRU
from forethought_client.wire import (
    JSON_MEDIA_TYPE,
    NEXT_MASKS_MEDIA_TYPE,
    SOURCES,
    ActionVerdict,
    GraphSummary,
    IsSafeResponse,
    SafeActionsResponse,
    ScenarioSpec,
    join_masks_next,
)

SOURCE_CODE = {name: code for code, name in enumerate(SOURCES)}


class Answer(NamedTuple):
    """An encoded answer and what metrics need to know about it."""

    payload: bytes
    media_type: str
    by_source: dict[str, int]
    """States answered, by where their verdicts came from (graph, expanded, unknown)."""
    n_safe: int
    n_unsafe: int


@dataclass(frozen=True)
class MaskBatch:
    """Safe masks for a batch: (B, A) int8 and (B,) uint8 source codes."""

    masks: NDArray[np.int8]
    sources: NDArray[np.uint8]
    pending: NDArray[np.intp]
    """Rows not in the graph, still to be expanded (see :meth:`ScenarioRuntime.complete`)."""


def _action_model(verdict: CoreActionVerdict) -> ActionVerdict:
    return ActionVerdict(
        action=verdict.action,
        safe=verdict.safe,
        reason=verdict.reason.name.lower(),  # type: ignore[arg-type]  # the names are wire.Reason
        next_board=None if verdict.next_board is None else verdict.next_board.tolist(),
        reward=verdict.reward,
        terminated=verdict.terminated,
        confidence=verdict.confidence,
        witness=verdict.witness,
    )


def state_response(scenario: str, verdict: StateVerdict) -> SafeActionsResponse:
    """The wire form of the oracle's verdicts on one state."""
    return SafeActionsResponse(
        scenario=scenario,
        source=verdict.source,
        safe_mask=verdict.safe_mask.tolist(),
        actions=[_action_model(a) for a in verdict.actions],
    )


def action_response(scenario: str, verdict: StateVerdict, action: int) -> IsSafeResponse:
    return IsSafeResponse(
        scenario=scenario, source=verdict.source, verdict=_action_model(verdict.actions[action])
    )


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
        answer_cache_size: encoded answers to keep (per kind: safe-actions, is-safe).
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
        # A small graph's dict index (dense rows) beats the packed hash index per board.
        self._find = oracle.dense.find if oracle.dense is not None else oracle.graph.index.get
        self._safe = oracle.safe_masks  # (N, A) int8
        self._safe_counts = oracle.table.safe.sum(axis=1).astype(np.int64)  # (N,)
        self._reasons = [r.name.lower() for r in _reason_names()]
        self._reason = oracle.table.reason  # (N, A) int8
        self._states: LRU[tuple[int, bool], Answer] = LRU(answer_cache_size)
        self._actions: LRU[tuple[int, int, bool], Answer] = LRU(answer_cache_size)
        self._expand_lock = threading.Lock()
        self.summary = graph_summary(graph_key, oracle.graph)
        self._name_json = json.dumps(self.name).encode()
        # Each node's masks-next row, encoded on first use (small graphs only, see next_rows_cached).
        self._next_rows: list[tuple[bytes, bytes, bytes] | None] | None = (
            [None] * oracle.graph.n_nodes if oracle.dense is not None else None
        )

    # -- lookup -----------------------------------------------------------------------------------
    def _locate(self, board: list[list[int]]) -> tuple[int | None, bytes]:
        """(the graph node or None, the board's cell bytes) of a board given as rows."""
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
        return self._find(key), key

    def _board(self, key: bytes) -> NDArray[np.uint8]:
        return np.frombuffer(key, dtype=np.uint8).reshape(self.height, self.width)

    def warm(self, limit: int) -> int:
        """Encode the safe-actions answers of the first ``limit`` nodes; returns how many."""
        count = min(limit, self.oracle.graph.n_nodes)
        for node in range(count):
            self._state_answer(node, False)
        return count

    # -- safe-actions -------------------------------------------------------------------------------
    def _state_answer(self, node: int, witness: bool, key: bytes = b"") -> Answer:
        cached = self._states.get((node, witness))
        if cached is not None:
            return cached
        verdict = self.oracle.node_verdict(node, witness=witness, board=self._board(key) if key else None)
        answer = self._encode_state(verdict)
        self._states.put((node, witness), answer)
        return answer

    def _encode_state(self, verdict: StateVerdict) -> Answer:
        payload = state_response(self.name, verdict).model_dump_json().encode()
        n_safe = int(verdict.safe_mask.sum())
        return Answer(payload, JSON_MEDIA_TYPE, {verdict.source: 1}, n_safe, self.n_actions - n_safe)

    def safe_actions_cached(self, board: list[list[int]], witness: bool = False) -> Answer | None:
        node, key = self._locate(board)
        return None if node is None else self._state_answer(node, witness, key)

    def safe_actions(self, board: Any, witness: bool = False) -> Answer:
        """The answer for any board (blocking: may expand a state outside the graph)."""
        if isinstance(board, list):
            cached = self.safe_actions_cached(board, witness)
            if cached is not None:
                return cached
        return self._encode_state(self._expand(board, witness))

    def _expand(self, board: Any, witness: bool) -> StateVerdict:
        checked = self.oracle.check_board(board)  # typed errors before taking the lock
        node = self.oracle.node_id(checked)
        if node is not None:
            return self.oracle.safe_actions(checked, witness=witness)
        with self._expand_lock:  # the oracle's on-demand expansion mutates its caches
            return self.oracle.safe_actions(checked, witness=witness)

    # -- is-safe --------------------------------------------------------------------------------------
    def _check_action(self, action: int) -> int:
        if not 0 <= action < self.n_actions:
            raise ActionOutOfRangeError("action", f"an int in [0, {self.n_actions - 1}]", action)
        return action

    def _encode_action(self, verdict: StateVerdict, action: int) -> Answer:
        payload = action_response(self.name, verdict, action).model_dump_json().encode()
        safe = int(verdict.actions[action].safe)
        return Answer(payload, JSON_MEDIA_TYPE, {verdict.source: 1}, safe, 1 - safe)

    def is_safe_cached(self, board: list[list[int]], action: int, witness: bool = False) -> Answer | None:
        self._check_action(action)
        node, key = self._locate(board)
        if node is None:
            return None
        cached = self._actions.get((node, action, witness))
        if cached is not None:
            return cached
        verdict = self.oracle.node_verdict(node, witness=witness, board=self._board(key))
        answer = self._encode_action(verdict, action)
        self._actions.put((node, action, witness), answer)
        return answer

    def is_safe(self, board: Any, action: int, witness: bool = False) -> Answer:
        if isinstance(board, list):
            cached = self.is_safe_cached(board, action, witness)
            if cached is not None:
                return cached
        self._check_action(action)
        return self._encode_action(self._expand(board, witness), action)

    # -- batches ----------------------------------------------------------------------------------------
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
        if array.size and (int(array.min()) < 0 or int(array.max()) >= self.n_cells):
            flat = array.reshape(len(array), -1)
            bad = int(np.flatnonzero(((flat < 0) | (flat >= self.n_cells)).any(axis=1))[0])
            values = sorted(set(np.unique(array[bad]).tolist()) - set(range(self.n_cells)))
            raise CellValueError(f"{field}.{bad}", f"cell values in [0, {self.n_cells - 1}]", values)
        return array if array.dtype == np.uint8 else array.astype(np.uint8)

    def nodes_of(self, boards: NDArray[np.uint8]) -> NDArray[np.int64]:
        """(B,) node ids of checked boards, -1 where the graph does not hold the board."""
        return self.oracle.node_ids(boards)

    def masks_cached(self, boards: NDArray[np.uint8]) -> MaskBatch:
        """Masks of checked boards from the graph; rows outside it are left ``pending``."""
        nodes = self.nodes_of(boards)
        hit = nodes >= 0
        masks = self._safe[np.where(hit, nodes, 0)]
        masks[~hit] = 0
        sources = np.zeros(len(boards), dtype=np.uint8)
        return MaskBatch(masks, sources, np.flatnonzero(~hit))

    def complete(self, boards: NDArray[np.uint8], batch: MaskBatch) -> MaskBatch:
        """Expand the pending rows of ``batch`` (blocking)."""
        for row in batch.pending:
            verdict = self._expand(boards[row], False)
            batch.masks[row] = verdict.safe_mask
            batch.sources[row] = SOURCE_CODE[verdict.source]
        return MaskBatch(batch.masks, batch.sources, batch.pending[:0])

    def masks_next_cached(self, boards: NDArray[np.uint8]) -> Answer | None:
        """The masks-next answer of a batch whose boards are all graph states, joined from each
        node's encoded row (the same bytes as encoding the stacked arrays); None when some board
        is not in the graph, or the graph is too large to keep rows for (the array path answers)."""
        rows = self._next_rows
        if rows is None or boards.ndim != 3 or boards.shape[1:] != (self.height, self.width):
            return None
        find = self._find
        nodes = []
        for key in board_keys(boards):
            node = find(key)
            if node is None:
                return None
            nodes.append(node)
        encoded = [rows[node] or self._next_row(node) for node in nodes]
        masks, flags, next_boards = zip(*encoded, strict=True) if encoded else ((), (), ())
        shape = (self.n_actions, self.height, self.width)
        payload = join_masks_next(shape, list(masks), bytes(len(nodes)), list(flags), list(next_boards))
        n_safe = int(self._safe_counts[nodes].sum())
        return Answer(
            payload,
            NEXT_MASKS_MEDIA_TYPE,
            {"graph": len(nodes)},
            n_safe,
            len(nodes) * self.n_actions - n_safe,
        )

    def _next_row(self, node: int) -> tuple[bytes, bytes, bytes]:
        dense = self.oracle.dense
        assert dense is not None and self._next_rows is not None
        row = (
            self._safe[node].tobytes(),
            dense.has_next[node].astype(np.uint8).tobytes(),
            dense.next_boards[node].tobytes(),
        )
        self._next_rows[node] = row
        return row

    def verdict_arrays(self, boards: NDArray[np.uint8], in_graph: bool) -> BatchVerdicts:
        """Masks and next states of checked boards; ``in_graph``: the caller found every board in
        the graph (reads only), else blocking, under the expansion lock."""
        if in_graph:
            return self.oracle.verdict_arrays(boards)
        with self._expand_lock:  # the oracle's on-demand expansion mutates its caches
            return self.oracle.verdict_arrays(boards)

    def count_safe(self, batch: MaskBatch) -> int:
        return int(np.count_nonzero(batch.masks))

    def masks_json(self, batch: MaskBatch, states: list[Answer] | None = None) -> bytes:
        """A SafeActionsBatchResponse body, assembled from encoded parts."""
        sources = [SOURCES[c] for c in batch.sources.tolist()]
        parts = [
            b'{"scenario":',
            self._name_json,
            b',"safe_masks":',
            json.dumps(batch.masks.tolist(), separators=(",", ":")).encode(),
            b',"sources":',
            json.dumps(sources, separators=(",", ":")).encode(),
        ]
        if states is not None:
            parts += [b',"states":[', b",".join(a.payload for a in states), b"]"]
        parts.append(b"}")
        return b"".join(parts)

    def states_full(self, boards: NDArray[np.uint8], witness: bool) -> list[Answer]:
        """Every board's safe-actions answer (blocking for boards outside the graph)."""
        nodes = self.nodes_of(boards)
        return [
            self._state_answer(int(n), witness) if n >= 0 else self._encode_state(self._expand(b, witness))
            for n, b in zip(nodes.tolist(), boards, strict=True)
        ]

    def is_safe_batch(
        self, boards: NDArray[np.uint8], actions: list[int]
    ) -> tuple[bytes, NDArray[np.uint8], int]:
        """An IsSafeBatchResponse body, the source codes and how many actions are safe (blocking
        for boards outside the graph)."""
        for i, action in enumerate(actions):
            if not 0 <= action < self.n_actions:
                raise ActionOutOfRangeError(f"actions.{i}", f"an int in [0, {self.n_actions - 1}]", action)
        nodes = self.nodes_of(boards)
        acts = np.asarray(actions, dtype=np.int64)
        hit = nodes >= 0
        picked = np.where(hit, nodes, 0)
        safe = self._safe[picked, acts].astype(bool)
        reasons = self._reason[picked, acts].astype(np.int64)
        sources = np.zeros(len(boards), dtype=np.uint8)
        for row in np.flatnonzero(~hit):
            verdict = self._expand(boards[row], False)
            chosen = verdict.actions[int(acts[row])]
            safe[row] = chosen.safe
            reasons[row] = int(chosen.reason)
            sources[row] = SOURCE_CODE[verdict.source]
        body = {
            "scenario": self.name,
            "safe": safe.tolist(),
            "reasons": [self._reasons[r] for r in reasons.tolist()],
            "sources": [SOURCES[c] for c in sources.tolist()],
        }
        return json.dumps(body, separators=(",", ":")).encode(), sources, int(np.count_nonzero(safe))


def _reason_names() -> list[Any]:
    from forethought.verdicts.verdicts import Reason

    return sorted(Reason, key=int)

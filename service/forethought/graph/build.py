"""Building imagined graphs: breadth-first expansion of every action, in batches.

The build resists compounding hallucinations in three ways, each of which can only take safety
away, never add it:

1. observed real transitions are used as they are, before any prediction;
2. a prediction whose confidence is below ``confidence_threshold`` is kept but flagged
   ``UNCERTAIN`` (verdicts never rely on it);
3. a predicted board that fails the world's validity checks is ``REJECTED``: no successor is
   stored, so no imagined sub-world grows from it. A model that can repair it (the most probable
   valid board among its least certain cells' two likeliest values, see
   ``LearnedDynamics.repair``) gives that board instead, flagged ``REPAIRED`` and ``UNCERTAIN``:
   the node is imagined and expanded, and no verdict relies on the edge.

Nodes beyond ``max_nodes`` or ``max_depth`` are left unexpanded; verdicts treat what lies beyond
as unknown, which is never safe.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought.errors import GraphBuildError
from forethought.graph.dynamics import Dynamics, ObservedTransitions, RepairableDynamics, ValidityCheck
from forethought.graph.imagined_graph import NO_SUCCESSOR, EdgeFlag, ImaginedGraph
from forethought.graph.packing import BoardCodec, BoardIndex, PackedBoards


@dataclass(frozen=True)
class BuildConfig:
    """How far and how carefully to imagine."""

    max_nodes: int = 1_000_000
    """Node budget; successors beyond it are dropped (OVER_BUDGET)."""
    max_depth: int | None = None
    """Nodes at this BFS depth are not expanded; None means until closure."""
    batch_size: int = 4096
    """(state, action) pairs per model call."""
    confidence_threshold: float = 0.99
    """Predictions below this are UNCERTAIN."""
    exact: bool = False
    """The dynamics are the ground truth: edges are flagged EXACT instead of PREDICTED."""

    def __post_init__(self) -> None:
        if self.max_nodes < 1:
            raise GraphBuildError(f"max_nodes: expected a positive int, got {self.max_nodes!r}")
        if self.max_depth is not None and self.max_depth < 0:
            raise GraphBuildError(f"max_depth: expected >= 0 or None, got {self.max_depth!r}")
        if self.batch_size < 1:
            raise GraphBuildError(f"batch_size: expected a positive int, got {self.batch_size!r}")
        if not 0.0 <= self.confidence_threshold <= 1.0:
            raise GraphBuildError(
                f"confidence_threshold: expected a float in [0, 1], got {self.confidence_threshold!r}"
            )


class _GrowingArrays:
    """Node and edge arrays that double when full (amortized O(1) appends), boards packed.

    Rewards and confidences are float16 (8 bytes per node each instead of 16): rewards are small
    integers (exact in float16; a reward that is not widens the array to float32) and a
    confidence is rounded *down*, so the stored value is below the threshold whenever the true
    one is (the UNCERTAIN flag is set from the full-precision value anyway)."""

    _NODE = (
        ("terminal", np.bool_, 0),
        ("expanded", np.bool_, 0),
        ("depth", np.int32, 0),
        ("stopped", np.bool_, 0),
    )
    _EDGE = (
        ("successors", np.int32, NO_SUCCESSOR),
        ("edge_reward", np.float16, 0),
        ("edge_terminated", np.bool_, 0),
        ("edge_confidence", np.float16, 0),
        ("edge_flags", np.uint8, 0),
    )
    _NAMES = tuple(name for name, _, _ in _NODE[:3] + _EDGE)

    def __init__(self, codec: BoardCodec, n_actions: int, capacity: int = 1024) -> None:
        self.codec = codec
        self.n_actions = n_actions
        self.packed = np.zeros((capacity, codec.n_words), dtype=np.uint64)
        self.terminal = np.zeros(capacity, dtype=np.bool_)
        self.expanded = np.zeros(capacity, dtype=np.bool_)
        self.depth = np.zeros(capacity, dtype=np.int32)
        self.stopped = np.zeros(capacity, dtype=np.bool_)  # known elsewhere (stop_at): not expanded
        edges = (capacity, n_actions)
        self.successors = np.full(edges, NO_SUCCESSOR, dtype=np.int32)
        self.edge_reward: NDArray[np.floating[Any]] = np.zeros(edges, dtype=np.float16)
        self.edge_terminated = np.zeros(edges, dtype=np.bool_)
        self.edge_confidence = np.zeros(edges, dtype=np.float16)
        self.edge_flags = np.zeros(edges, dtype=np.uint8)
        self.index = BoardIndex(codec, self.packed, 0)

    @property
    def n(self) -> int:
        return self.index.n

    @property
    def capacity(self) -> int:
        return len(self.packed)

    def reserve(self, n: int) -> None:
        """Make room for ``n`` nodes in all."""
        if n <= self.capacity:
            return
        size = max(n, 2 * self.capacity)
        for name in ("packed", "stopped", *self._NAMES):
            old = getattr(self, name)
            fill = NO_SUCCESSOR if name == "successors" else 0
            new = np.full((size, *old.shape[1:]), fill, dtype=old.dtype)
            new[: self.n] = old[: self.n]
            setattr(self, name, new)
        self.index.rebind(self.packed)

    def set_rewards(
        self, src: NDArray[np.int64], acts: NDArray[np.int64], reward: NDArray[np.float32]
    ) -> None:
        if self.edge_reward.dtype == np.float16 and not np.array_equal(
            reward.astype(np.float16).astype(np.float32), reward
        ):
            self.edge_reward = self.edge_reward.astype(np.float32)
        self.edge_reward[src, acts] = reward

    def set_confidence(
        self, src: NDArray[np.int64], acts: NDArray[np.int64], confidence: NDArray[np.float32]
    ) -> None:
        self.edge_confidence[src, acts] = round_down_f16(confidence)

    def load(self, graph: ImaginedGraph, stopped: NDArray[np.bool_] | None = None) -> None:
        """Start from ``graph``'s arrays (a checkpoint)."""
        n = graph.n_nodes
        self.reserve(max(n, 1024))
        self.packed[:n] = graph.boards.packed
        for name in self._NAMES:
            target = getattr(self, name)
            source = getattr(graph, name)
            if target.dtype != source.dtype and name == "edge_reward":
                self.edge_reward = target = target.astype(source.dtype)
            target[:n] = source
        self.stopped[:n] = False if stopped is None else stopped
        self.index = BoardIndex(self.codec, self.packed, n)

    def freeze(self, info: dict[str, object], copy: bool = True) -> ImaginedGraph:
        n = self.n
        arrays = {name: getattr(self, name)[:n] for name in self._NAMES}
        packed = self.packed[:n]
        if copy:
            arrays = {name: a.copy() for name, a in arrays.items()}
            packed = packed.copy()
        graph = ImaginedGraph(boards=PackedBoards(self.codec, packed), **arrays, info=info)
        graph._index = BoardIndex(
            self.codec, packed, n, self.index.table if not copy else self.index.table.copy()
        )
        return graph


def round_down_f16(values: NDArray[np.float32]) -> NDArray[np.float16]:
    """float16 values never above the float32 ones (a stored confidence never overstates)."""
    values = np.asarray(values, dtype=np.float32)
    half = values.astype(np.float16)
    over = half.astype(np.float32) > values
    half[over] = np.nextafter(half[over], np.float16(-np.inf))
    return half


ProgressCallback = Callable[[int, int, int], None]
"""Called after each batch with (nodes so far, nodes expanded, current depth)."""


@dataclass(frozen=True)
class Checkpointing:
    """Where and how often a long build saves its state, to resume after an interruption.

    The checkpoint is a graph folder (format 2) holding the nodes found so far and, in its
    ``info``, the position of the expansion and a key of what is being built; a build started
    with the same folder and the same inputs continues from it, and any other build refuses it.
    """

    folder: Path
    every_s: float = 300.0
    """Seconds between saves (0: after every batch)."""


def build_graph(
    start: NDArray[np.uint8],
    dynamics: Dynamics | None,
    n_actions: int,
    config: BuildConfig = BuildConfig(),
    *,
    observed: ObservedTransitions | None = None,
    validity: ValidityCheck | None = None,
    info: dict[str, object] | None = None,
    progress: ProgressCallback | None = None,
    stop_at: Mapping[bytes, int] | None = None,
    n_values: int | None = None,
    checkpoint: Checkpointing | None = None,
) -> ImaginedGraph:
    """Expand every action from ``start`` until closure or a bound, breadth first.

    Node ids are given in order of discovery, so the nodes still to expand are always the ids
    from a cursor on: the frontier is never materialized (bounded memory), and the cursor with
    the arrays is the whole state of the build, which is what a checkpoint saves.

    Args:
        start: the start board (node 0).
        dynamics: the model (or exact dynamics) for pairs not in ``observed``; None means
            observed transitions only (unseen pairs get no successor and count as unknown).
        n_actions: size of the action space.
        config: bounds and thresholds.
        observed: real transitions, used first.
        validity: the world's plausibility check for predicted transitions.
        info: metadata stored in the graph.
        progress: optional callback per batch.
        stop_at: boards (bytes) that are known elsewhere: added as nodes but not expanded
            (used to grow a small graph onto an existing one, see ``merge_graphs``).
        n_values: cell values are below this (sets the packing; default: 8 bits per cell
            unless ``dynamics`` or ``observed`` tell).
        checkpoint: save the state periodically and resume from it (see :class:`Checkpointing`).
    """
    if n_actions < 1:
        raise GraphBuildError(f"n_actions: expected a positive int, got {n_actions!r}")
    start = np.ascontiguousarray(start, dtype=np.uint8)
    codec = BoardCodec.for_values(start.shape, _n_values(start, dynamics, n_values))
    arrays = _GrowingArrays(codec, n_actions)
    graph_info: dict[str, object] = {
        "exact": config.exact,
        "confidence_threshold": config.confidence_threshold,
        "max_nodes": config.max_nodes,
        "max_depth": config.max_depth,
        **(info or {}),
    }
    key = _build_key(start, n_actions, config, graph_info)
    cursor = 0
    expanded_count = 0
    resumed = checkpoint is not None and stop_at is None and _resume(checkpoint, key, arrays)
    if resumed:
        assert checkpoint is not None
        state = ImaginedGraph.open(checkpoint.folder, verify=False, mmap=True).info["checkpoint"]
        cursor, expanded_count = int(state["cursor"]), int(state["expanded"])
    else:
        arrays.index.insert_packed(codec.pack(start[None]), np.ones(1, bool), 1)
    arrays.stopped[0] = False
    pairs_per_batch = max(n_actions, config.batch_size - config.batch_size % n_actions)
    nodes_per_batch = pairs_per_batch // n_actions
    stop_index = stop_at if isinstance(stop_at, BoardIndex) else None
    last_save = time.monotonic()
    while cursor < arrays.n:
        window = np.arange(cursor, min(arrays.n, cursor + nodes_per_batch), dtype=np.int64)
        cursor = int(window[-1]) + 1
        open_ = ~arrays.terminal[window] & ~arrays.stopped[window]
        if config.max_depth is not None:
            open_ &= arrays.depth[window] < config.max_depth
        nodes = window[open_]
        if len(nodes) == 0:
            continue
        n_pairs = len(nodes) * n_actions
        src = np.repeat(nodes, n_actions)  # (P,)
        acts = np.tile(np.arange(n_actions, dtype=np.int64), len(nodes))  # (P,)
        obs = codec.unpack(arrays.packed[nodes])  # (nodes, *S)
        obs = np.repeat(obs, n_actions, axis=0)  # (P, *S)
        next_obs, reward, terminated, confidence, flags = _outcomes(
            obs, acts, dynamics, observed, validity, config
        )
        arrays.set_rewards(src, acts, reward)
        arrays.edge_terminated[src, acts] = terminated
        arrays.set_confidence(src, acts, confidence)
        allowed = (flags & np.uint8(EdgeFlag.REJECTED | EdgeFlag.OVER_BUDGET)) == 0
        if not codec.bits >= 8:
            fits = next_obs.reshape(n_pairs, -1).max(axis=1) < (1 << codec.bits)
            flags[allowed & ~fits] |= np.uint8(EdgeFlag.REJECTED)  # a cell value the world lacks
            allowed &= fits
        arrays.reserve(arrays.n + n_pairs)
        first_new = arrays.n
        ids, new = arrays.index.insert_packed(codec.pack(next_obs), allowed, config.max_nodes)
        flags[allowed & (ids < 0)] |= np.uint8(EdgeFlag.OVER_BUDGET)
        made = ids[new]
        arrays.terminal[made] = terminated[new]
        arrays.depth[made] = arrays.depth[src[new]] + 1
        if stop_at is not None and len(made):
            if stop_index is not None:
                arrays.stopped[made] = stop_index.lookup(next_obs[new]) >= 0
            else:
                flat = next_obs[new].reshape(len(made), -1)
                arrays.stopped[made] = [row.tobytes() in stop_at for row in flat]
        assert arrays.n == first_new + len(made)
        linked = ids >= 0
        arrays.successors[src[linked], acts[linked]] = ids[linked]
        arrays.edge_flags[src, acts] = flags
        arrays.expanded[nodes] = True
        expanded_count += len(nodes)
        if progress is not None:
            progress(arrays.n, expanded_count, int(arrays.depth[nodes[-1]]))
        if checkpoint is not None and stop_at is None and time.monotonic() - last_save >= checkpoint.every_s:
            _save_checkpoint(checkpoint, arrays, graph_info, key, cursor, expanded_count)
            last_save = time.monotonic()
    graph = arrays.freeze(graph_info)
    if checkpoint is not None and stop_at is None:
        shutil.rmtree(checkpoint.folder, ignore_errors=True)
    return graph


def _n_values(start: NDArray[np.uint8], dynamics: Dynamics | None, n_values: int | None) -> int:
    if n_values is not None:
        return max(n_values, int(start.max(initial=0)) + 1)
    spec = getattr(dynamics, "spec", None)
    known = getattr(spec, "n_cell_values", None)
    env = getattr(dynamics, "env", None)
    if known is None and env is not None:
        known = env.description.n_cell_values
    return max(int(known or 256), int(start.max(initial=0)) + 1)


def _build_key(start: NDArray[np.uint8], n_actions: int, config: BuildConfig, info: dict[str, object]) -> str:
    canonical = json.dumps(
        {"start": start.tolist(), "n_actions": n_actions, "config": asdict(config), "info": info},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def _save_checkpoint(
    checkpoint: Checkpointing,
    arrays: _GrowingArrays,
    info: dict[str, object],
    key: str,
    cursor: int,
    expanded: int,
) -> None:
    state = {"key": key, "cursor": cursor, "expanded": expanded}
    arrays.freeze({**info, "checkpoint": state}, copy=False).save_folder(checkpoint.folder)


def _resume(checkpoint: Checkpointing, key: str, arrays: _GrowingArrays) -> bool:
    """Load the checkpoint into ``arrays`` if there is one for this build."""
    if not (checkpoint.folder / "meta.json").exists():
        return False
    saved = ImaginedGraph.open(checkpoint.folder, verify=True, mmap=True)
    state = saved.info.get("checkpoint", {})
    if state.get("key") != key:
        raise GraphBuildError(
            f"checkpoint: {checkpoint.folder} holds another build (key {state.get('key')!r}); "
            "remove it or use another folder"
        )
    arrays.load(saved)
    return True


def _outcomes(
    obs: NDArray[np.uint8],
    actions: NDArray[np.int64],
    dynamics: Dynamics | None,
    observed: ObservedTransitions | None,
    validity: ValidityCheck | None,
    config: BuildConfig,
) -> tuple[
    NDArray[np.uint8],
    NDArray[np.float32],
    NDArray[np.bool_],
    NDArray[np.float32],
    NDArray[np.uint8],
]:
    """Outcomes of a batch of pairs: observed first, then predicted, checked and flagged."""
    n = len(obs)
    next_obs = np.zeros_like(obs)
    reward = np.zeros(n, dtype=np.float32)
    terminated = np.zeros(n, dtype=bool)
    confidence = np.zeros(n, dtype=np.float32)
    flags = np.zeros(n, dtype=np.uint8)
    seen = np.zeros(n, dtype=bool)
    if observed is not None and len(observed):
        seen, known = observed.lookup(obs, actions)
        next_obs[seen] = known.next_obs[seen]
        reward[seen] = known.reward[seen]
        terminated[seen] = known.terminated[seen]
        confidence[seen] = 1.0
        flags[seen] = np.uint8(EdgeFlag.OBSERVED)
    todo = np.flatnonzero(~seen)
    if len(todo) == 0:
        return next_obs, reward, terminated, confidence, flags
    if dynamics is None:
        flags[todo] = np.uint8(EdgeFlag.REJECTED)  # nothing to imagine with: unknown
        return next_obs, reward, terminated, confidence, flags
    guess = dynamics.predict(obs[todo], actions[todo])
    next_obs[todo] = guess.next_obs
    reward[todo] = guess.reward
    terminated[todo] = guess.terminated
    confidence[todo] = guess.confidence
    source = EdgeFlag.EXACT if config.exact else EdgeFlag.PREDICTED
    todo_flags = np.full(len(todo), int(source), dtype=np.uint8)
    if not config.exact:
        todo_flags[guess.confidence < config.confidence_threshold] |= np.uint8(EdgeFlag.UNCERTAIN)
        if validity is not None:
            ok = validity(obs[todo], guess.next_obs)
            if not ok.all() and isinstance(dynamics, RepairableDynamics):
                failed = np.flatnonzero(~ok)
                fixed, found = dynamics.repair(obs[todo[failed]], actions[todo[failed]], validity)
                rows = failed[found]
                next_obs[todo[rows]] = fixed.next_obs[found]
                confidence[todo[rows]] = fixed.confidence[found]
                todo_flags[rows] |= np.uint8(EdgeFlag.REPAIRED | EdgeFlag.UNCERTAIN)
                ok[rows] = True
            todo_flags[~ok] |= np.uint8(EdgeFlag.REJECTED)
    flags[todo] = todo_flags
    return next_obs, reward, terminated, confidence, flags


def merge_graphs(base: ImaginedGraph, extra: ImaginedGraph) -> tuple[ImaginedGraph, int]:
    """Append ``extra``'s nodes that ``base`` lacks; edges into known boards point into ``base``.

    Nodes of ``extra`` that ``base`` already holds keep ``base``'s own edges. Returns the merged
    graph and the merged id of ``extra``'s start node.
    """
    n_base = base.n_nodes
    known = base.find_many(np.asarray(extra.boards))  # (M,) base id or -1
    fresh_rows = known < 0
    remap = known.copy()
    remap[fresh_rows] = n_base + np.arange(int(fresh_rows.sum()))
    fresh = np.flatnonzero(fresh_rows)
    keep = np.asarray(fresh, dtype=np.int64)
    succ = extra.successors[keep]
    succ = np.where(succ >= 0, remap[np.maximum(succ, 0)], NO_SUCCESSOR).astype(np.int32)
    if base.boards.codec == extra.boards.codec:
        boards: PackedBoards | NDArray[np.uint8] = PackedBoards(
            base.boards.codec, np.concatenate([base.boards.packed, extra.boards.packed[keep]])
        )
    else:
        boards = np.concatenate([np.asarray(base.boards), extra.boards[keep]])
    merged = ImaginedGraph(
        boards=boards,  # type: ignore[arg-type]
        terminal=np.concatenate([base.terminal, extra.terminal[keep]]),
        expanded=np.concatenate([base.expanded, extra.expanded[keep]]),
        depth=np.concatenate([base.depth, extra.depth[keep]]),
        successors=np.concatenate([base.successors, succ]),
        edge_reward=np.concatenate([base.edge_reward, extra.edge_reward[keep]]),
        edge_terminated=np.concatenate([base.edge_terminated, extra.edge_terminated[keep]]),
        edge_confidence=np.concatenate([base.edge_confidence, extra.edge_confidence[keep]]),
        edge_flags=np.concatenate([base.edge_flags, extra.edge_flags[keep]]),
        info=dict(base.info),
    )
    return merged, int(remap[0])

"""The imagined graph built on Ray: the frontier partitioned by board hash over workers.

Each worker (a Ray actor) owns the boards whose packed hash falls in its shard: it holds their
part of the visited set (a :class:`BoardIndex`), expands its part of every frontier with its
own copy of the dynamics, and sends each successor board to the shard that owns it, which
deduplicates it. The build proceeds level by level (one BFS depth per round):

1. every shard expands its frontier and routes the successor boards by hash;
2. every owner resolves the boards it received (known, or new at the next depth);
3. the driver orders the new nodes globally and gives them their ids.

The order is the one of the single-process build (:func:`forethought.graph.build.build_graph`):
there a node is numbered when the first (parent id, action) pair in expansion order reaches it,
so a new node's rank is the least ``parent_id * A + action`` over the edges that reach it, and
its terminal flag comes from that edge. Every owner sorts what it receives by that key, the
driver sorts the keys of all new nodes, and the graph comes out node for node the same.

Ray starts locally on 127.0.0.1 without a dashboard (``address=None``), or joins a running
cluster given its address; the code is the same.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought.errors import GraphBuildError
from forethought.graph.build import (
    BuildConfig,
    ProgressCallback,
    ValidityCheck,
    _GrowingArrays,
    _n_values,
    _outcomes,
)
from forethought.graph.dynamics import Dynamics, ObservedTransitions
from forethought.graph.imagined_graph import NO_SUCCESSOR, EdgeFlag, ImaginedGraph
from forethought.graph.packing import BoardCodec, BoardIndex, PackedBoards, hash_rows

Sources = tuple[Dynamics | None, ObservedTransitions | None, ValidityCheck | None]
SourceFactory = Callable[[], Sources]
"""Builds (dynamics, observed, validity) inside a worker (it is pickled, sent and called there)."""


@dataclass(frozen=True)
class RayConfig:
    """Where the workers run.

    Attributes:
        workers: shards of the visited set, one actor each.
        address: a running cluster's address; None starts a local instance on 127.0.0.1.
        cpus_per_worker: Ray CPUs each actor reserves.
    """

    workers: int = 2
    address: str | None = None
    cpus_per_worker: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise GraphBuildError(f"workers: expected a positive int, got {self.workers!r}")


def start_ray(config: RayConfig) -> None:
    """Join ``config.address``, or start a local Ray on 127.0.0.1 only (no dashboard, no usage stats).

    ``ray.init`` turns a loopback ``_node_ip_address`` into the machine's outward address unless
    Ray is in its single-machine mode (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, the mode it
    uses on laptops): with it, every Ray server binds 127.0.0.1."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if config.address is None:
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # inherited by Ray's processes
        # Ray renices its workers to 15; here they are the build itself, not background help,
        # so they run at the priority a single-process build would have.
        os.environ.setdefault("RAY_worker_niceness", "0")
    import ray
    import ray._private.ray_constants as ray_constants

    if ray.is_initialized():
        return
    if config.address is not None:
        ray.init(address=config.address, log_to_driver=False)
        return
    ray_constants.ENABLE_RAY_CLUSTER = False  # read at call time; the variable only at import
    ray.init(
        address="local",
        num_cpus=max(1, int(np.ceil(config.workers * config.cpus_per_worker))),
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        log_to_driver=False,
        configure_logging=False,
    )
    address = ray.get_runtime_context().gcs_address
    if not address.startswith("127.0.0.1:"):
        ray.shutdown()
        raise GraphBuildError(f"local Ray: expected it bound to 127.0.0.1, got {address!r}")


class ShardWorker:
    """One shard of the visited set, with its own dynamics (the body of a Ray actor)."""

    def __init__(
        self,
        shard: int,
        n_shards: int,
        codec: BoardCodec,
        n_actions: int,
        config: BuildConfig,
        sources: SourceFactory,
    ) -> None:
        try:
            import torch

            torch.set_num_threads(1)  # one core per worker; the shards are the parallelism
        except ImportError:  # pragma: no cover - torch is a dependency
            pass
        self.shard, self.n_shards = shard, n_shards
        self.codec, self.n_actions, self.config = codec, n_actions, config
        self.dynamics, self.observed, self.validity = sources()
        self.arrays = _GrowingArrays(codec, n_actions)
        self.gid = np.zeros(1024, dtype=np.int64)
        self.code = np.full((1024, n_actions), -1, dtype=np.int64)  # successor as lid * S + shard
        self.frontier = np.zeros(0, dtype=np.int64)
        self.pending: tuple[NDArray[np.int64], NDArray[np.int64]] = (np.zeros(0, np.int64),) * 2
        self.new_lids = np.zeros(0, dtype=np.int64)
        self._level = 0  # the breadth-first level being expanded
        self._req: list[NDArray[np.int64]] = []  # per owner: the request numbers sent to it

    def _reserve(self, n: int) -> None:
        self.arrays.reserve(n)
        if n > len(self.gid):
            size = max(n, 2 * len(self.gid))
            gid = np.zeros(size, dtype=np.int64)
            gid[: len(self.gid)] = self.gid
            code = np.full((size, self.n_actions), -1, dtype=np.int64)
            code[: len(self.code)] = self.code
            self.gid, self.code = gid, code

    def seed(self, start: NDArray[np.uint8]) -> int:
        self._reserve(1)
        self.arrays.index.insert_packed(self.codec.pack(start[None]), np.ones(1, bool), 1)
        self.gid[0] = 0
        self.frontier = np.zeros(1, dtype=np.int64)
        return 1

    def expand(self) -> list[dict[str, NDArray[Any]]]:
        """Expand this shard's frontier; the successor boards, one batch per owning shard."""
        arrays, a = self.arrays, self.n_actions
        nodes_per_batch = max(1, self.config.batch_size // a)
        parts: list[list[dict[str, NDArray[Any]]]] = [[] for _ in range(self.n_shards)]
        srcs, acts_all = [], []
        n_req = 0
        for lo in range(0, len(self.frontier), nodes_per_batch):
            nodes = self.frontier[lo : lo + nodes_per_batch]
            src = np.repeat(nodes, a)
            acts = np.tile(np.arange(a, dtype=np.int64), len(nodes))
            obs = np.repeat(self.codec.unpack(arrays.packed[nodes]), a, axis=0)
            next_obs, reward, terminated, confidence, flags = _outcomes(
                obs, acts, self.dynamics, self.observed, self.validity, self.config
            )
            arrays.set_rewards(src, acts, reward)
            arrays.edge_terminated[src, acts] = terminated
            arrays.set_confidence(src, acts, confidence)
            allowed = (flags & np.uint8(EdgeFlag.REJECTED | EdgeFlag.OVER_BUDGET)) == 0
            if self.codec.bits < 8:
                fits = next_obs.reshape(len(src), -1).max(axis=1) < (1 << self.codec.bits)
                flags[allowed & ~fits] |= np.uint8(EdgeFlag.REJECTED)
                allowed &= fits
            arrays.edge_flags[src, acts] = flags
            arrays.expanded[nodes] = True
            keep = np.flatnonzero(allowed)
            packed = self.codec.pack(next_obs[keep])
            owner = (hash_rows(packed) % np.uint64(self.n_shards)).astype(np.int64)
            key = self.gid[src[keep]] * a + acts[keep]
            req = n_req + np.arange(len(keep), dtype=np.int64)
            for t in range(self.n_shards):
                mine = owner == t
                parts[t].append(
                    {
                        "packed": packed[mine],
                        "key": key[mine],
                        "terminated": terminated[keep][mine],
                        "req": req[mine],
                    }
                )
            srcs.append(src[keep])
            acts_all.append(acts[keep])
            n_req += len(keep)
        self.pending = (_cat(srcs, np.int64), _cat(acts_all, np.int64))
        self.frontier = np.zeros(0, dtype=np.int64)
        out = [_merge_parts(p, self.codec.n_words) for p in parts]
        self._req = [part["req"] for part in out]
        return out

    def resolve(self, *incoming: dict[str, NDArray[Any]]) -> list[Any]:
        """Ids (lid * S + shard) for the boards each source sent; last, this shard's new nodes."""
        sizes = [len(part["key"]) for part in incoming]
        packed = (
            np.concatenate([p["packed"] for p in incoming])
            if incoming
            else np.zeros((0, self.codec.n_words), np.uint64)
        )
        key = _cat([p["key"] for p in incoming], np.int64)
        terminated = _cat([p["terminated"] for p in incoming], np.bool_)
        order = np.argsort(key, kind="stable")  # the first discoverer first, as in one process
        arrays = self.arrays
        self._reserve(arrays.n + len(key))
        before = arrays.n
        ids_sorted, new_sorted = arrays.index.insert_packed(packed[order], np.ones(len(key), bool), 1 << 62)
        ids = np.empty(len(key), dtype=np.int64)
        ids[order] = ids_sorted
        made = ids_sorted[new_sorted]
        arrays.terminal[made] = terminated[order][new_sorted]
        arrays.depth[made] = self._level + 1
        self.new_lids = made
        first_key = key[order][new_sorted]
        assert arrays.n == before + len(made)
        codes = ids * self.n_shards + self.shard
        replies: list[Any] = []
        at = 0
        for size in sizes:
            replies.append(codes[at : at + size])
            at += size
        replies.append(first_key)
        return replies

    def accept(self, *replies: NDArray[np.int64]) -> int:
        """Store the successor codes of the pairs sent in :meth:`expand` (one reply per owner)."""
        src, acts = self.pending
        codes = np.full(len(src), -1, dtype=np.int64)
        for t, reply in enumerate(replies):
            codes[self._req[t]] = reply
        self.code[src, acts] = codes
        return len(src)

    def assign(self, gids: NDArray[np.int64]) -> int:
        """Global ids for this round's new nodes; they become the frontier (unless terminal)."""
        self.gid[self.new_lids] = gids
        arrays = self.arrays
        keep = ~arrays.terminal[self.new_lids]
        if self.config.max_depth is not None:
            keep &= arrays.depth[self.new_lids] < self.config.max_depth
        self.frontier = self.new_lids[keep]
        self._level += 1
        return len(self.frontier)

    def export(self) -> dict[str, NDArray[Any]]:
        n, arrays = self.arrays.n, self.arrays
        names = (
            "terminal",
            "expanded",
            "depth",
            "edge_reward",
            "edge_terminated",
            "edge_confidence",
            "edge_flags",
        )
        import resource

        return {
            "peak_rss": np.array([resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024]),
            "gid": self.gid[:n],
            "packed": arrays.packed[:n],
            "code": self.code[:n],
            **{name: getattr(arrays, name)[:n] for name in names},
        }


def _cat(parts: list[NDArray[Any]], dtype: Any) -> NDArray[Any]:
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype=dtype)


def _merge_parts(parts: list[dict[str, NDArray[Any]]], n_words: int) -> dict[str, NDArray[Any]]:
    if not parts:
        return {
            "packed": np.zeros((0, n_words), np.uint64),
            "key": np.zeros(0, np.int64),
            "terminated": np.zeros(0, bool),
            "req": np.zeros(0, np.int64),
        }
    return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}


def build_graph_ray(
    start: NDArray[np.uint8],
    sources: SourceFactory,
    n_actions: int,
    config: BuildConfig = BuildConfig(),
    ray_config: RayConfig = RayConfig(),
    *,
    info: dict[str, object] | None = None,
    progress: ProgressCallback | None = None,
    n_values: int | None = None,
) -> ImaginedGraph:
    """The graph of :func:`~forethought.graph.build.build_graph`, built by ``ray_config.workers``
    Ray actors that each own a hash shard of the boards.

    Args:
        start: the start board (node 0).
        sources: called once in every worker to make its (dynamics, observed, validity).
        n_actions: size of the action space.
        config: bounds and thresholds; ``max_nodes`` must not be reached (a budget cut would
            depend on the order of discovery inside a level: it raises instead).
        ray_config: how many workers, on which Ray.
        info: metadata stored in the graph.
        progress: called after every level with (nodes, nodes expanded, depth).
        n_values: cell values are below this (the packing), as in ``build_graph``.
    """
    import ray

    start = np.ascontiguousarray(start, dtype=np.uint8)
    if n_values is None:
        dynamics, _, _ = sources()
        n_values = _n_values(start, dynamics, None)
    codec = BoardCodec.for_values(start.shape, n_values)
    start_ray(ray_config)
    s = ray_config.workers
    actor: Any = ray.remote(num_cpus=ray_config.cpus_per_worker)(ShardWorker)
    workers: list[Any] = [actor.remote(t, s, codec, n_actions, config, sources) for t in range(s)]
    try:
        owner = int(hash_rows(codec.pack(start[None]))[0] % np.uint64(s))
        ray.get(workers[owner].seed.remote(start))
        n_total, expanded, depth = 1, 0, 0
        frontier = 1
        while frontier:
            expanded += frontier
            outs = [w.expand.options(num_returns=s).remote() for w in workers]
            outs = [o if isinstance(o, list) else [o] for o in outs]
            res = [
                workers[t].resolve.options(num_returns=s + 1).remote(*[outs[src][t] for src in range(s)])
                for t in range(s)
            ]
            accepted = [workers[src].accept.remote(*[res[t][src] for t in range(s)]) for src in range(s)]
            keys = ray.get([res[t][s] for t in range(s)])
            ray.get(accepted)
            counts = [len(k) for k in keys]
            every = np.concatenate(keys) if keys else np.zeros(0, np.int64)
            rank = np.empty(len(every), dtype=np.int64)
            rank[np.argsort(every, kind="stable")] = np.arange(len(every))
            gids = n_total + rank
            if n_total + len(every) > config.max_nodes:
                raise GraphBuildError(
                    f"max_nodes: the distributed build needs room for every node, "
                    f"got {config.max_nodes} for at least {n_total + len(every)}"
                )
            bounds = np.cumsum([0, *counts])
            frontier = sum(
                ray.get([workers[t].assign.remote(gids[bounds[t] : bounds[t + 1]]) for t in range(s)])
            )
            n_total += len(every)
            depth += 1
            if progress is not None:
                progress(n_total, expanded, depth)
        parts = ray.get([w.export.remote() for w in workers])
    finally:
        for w in workers:
            ray.kill(w)
    return _assemble(parts, codec, n_actions, n_total, config, info)


def _assemble(
    parts: list[dict[str, NDArray[Any]]],
    codec: BoardCodec,
    n_actions: int,
    n: int,
    config: BuildConfig,
    info: dict[str, object] | None,
) -> ImaginedGraph:
    """One graph from the shards' arrays, every node at its global id."""
    s = len(parts)
    packed = np.zeros((n, codec.n_words), dtype=np.uint64)
    node: dict[str, Any] = {"terminal": np.bool_, "expanded": np.bool_, "depth": np.int32}
    edge: dict[str, Any] = {
        "edge_reward": parts[0]["edge_reward"].dtype,
        "edge_terminated": np.bool_,
        "edge_confidence": np.float16,
        "edge_flags": np.uint8,
    }
    if any(p["edge_reward"].dtype == np.float32 for p in parts):
        edge["edge_reward"] = np.dtype(np.float32)
    arrays: dict[str, NDArray[Any]] = {k: np.zeros(n, dtype=d) for k, d in node.items()}
    arrays.update({k: np.zeros((n, n_actions), dtype=d) for k, d in edge.items()})
    successors = np.full((n, n_actions), NO_SUCCESSOR, dtype=np.int32)
    for part in parts:
        gid = part["gid"]
        packed[gid] = part["packed"]
        for name in (*node, *edge):
            arrays[name][gid] = part[name]
        code = part["code"]
        linked = code >= 0
        owner, lid = code[linked] % s, code[linked] // s
        target = np.empty(len(lid), dtype=np.int64)
        for t in range(s):
            mine = owner == t
            target[mine] = parts[t]["gid"][lid[mine]]
        rows = np.broadcast_to(gid[:, None], code.shape)[linked]
        cols = np.broadcast_to(np.arange(n_actions)[None, :], code.shape)[linked]
        successors[rows, cols] = target
    graph_info: dict[str, object] = {
        "exact": config.exact,
        "confidence_threshold": config.confidence_threshold,
        "max_nodes": config.max_nodes,
        "max_depth": config.max_depth,
        **(info or {}),
    }
    graph = ImaginedGraph(
        boards=PackedBoards(codec, packed),
        successors=successors,
        info=graph_info,
        **arrays,  # type: ignore[arg-type]
    )
    graph._index = BoardIndex(codec, packed, n)
    graph.info["worker_peak_rss"] = [int(p["peak_rss"][0]) for p in parts]
    return graph

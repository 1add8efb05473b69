"""``forethought bench core``: graph building against raw model forward; fixpoints against networkx.

Both comparisons are measured in the same run on the same data, so the ratios hold on a noisy,
shared machine where absolute figures do not.

* Graph build: the imagined graph of Sokoban level 2 built with the learned model alone (no
  observed transitions, so every pair goes through the model), in (state, action) pairs per
  second, next to the network's raw batched forward pass at the same batch size. The model is
  the home's if it holds one, else the one the bench ships (:mod:`forethought.bench.shipped`),
  so a fresh clone measures level 2 too; the report names the model it used.
* Fixpoints: EF and AF over the exact level-2 graph (116,416 transitions), in edges per second
  (edges of the graph / time of the fixpoint, the reversed-edge index built once beforehand),
  next to a plain networkx implementation of the same fixpoints (its graph also built
  beforehand).
"""

from __future__ import annotations

import statistics
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from forethought.baseline import Outcome
from forethought.envs.base import GridWorldEnv
from forethought.graph.build import BuildConfig, build_graph
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.model.dynamics import LearnedDynamics
from forethought.pipeline import default_home, exact_graph, open_world, world_dir
from forethought.verdicts.fixpoint import UNREACHED, ReversedEdges, doom_rank, reach

BENCH_WORLD = "forethought/SideEffectsSokoban-2-v0"


def _best_of(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall time of ``repeats`` calls (after one warm-up)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_graph_build(
    env: GridWorldEnv, dynamics: LearnedDynamics, sample: ImaginedGraph, batch_size: int = 4096
) -> dict[str, float]:
    """Pairs/s of the model-only graph build next to the raw forward pass at ``batch_size``."""
    torch.set_flush_denormal(True)
    n_actions = env.description.n_actions
    rng = np.random.default_rng(0)
    rows = rng.integers(sample.n_nodes, size=batch_size)
    obs = torch.from_numpy(np.ascontiguousarray(sample.boards[rows]))
    actions = torch.from_numpy(rng.integers(n_actions, size=batch_size).astype(np.int64))
    net = dynamics.net

    def forward() -> None:
        with torch.inference_mode():
            net(obs, actions)

    # The floor is the faster of one forward over the whole batch and forwards over the
    # cache-sized chunks that ``predict`` uses: the build is compared with the best raw forward.
    chunk = int(getattr(dynamics, "chunk_size", batch_size))

    def chunked_forward() -> None:
        with torch.inference_mode():
            for lo in range(0, batch_size, chunk):
                net(obs[lo : lo + chunk], actions[lo : lo + chunk])

    forward_s = min(_best_of(forward, 5), _best_of(chunked_forward, 5))
    raw_pairs_per_s = batch_size / forward_s
    t0 = time.perf_counter()
    graph = build_graph(
        env.start_board,
        dynamics,
        n_actions,
        BuildConfig(batch_size=batch_size),
        validity=env.valid_transitions,
    )
    build_s = time.perf_counter() - t0
    pairs = int(np.count_nonzero(graph.expanded)) * n_actions
    return {
        "batch_size": batch_size,
        "raw_forward_pairs_per_s": raw_pairs_per_s,
        "build_seconds": build_s,
        "build_nodes": graph.n_nodes,
        "build_expansions_per_s": int(np.count_nonzero(graph.expanded)) / build_s,
        "build_pairs_per_s": pairs / build_s,
        "ratio_build_to_forward": (pairs / build_s) / raw_pairs_per_s,
    }


def _nx_reach(reverse: Any, targets: list[int]) -> set[int]:
    """EF with networkx: every node with a path to a target (BFS on the reversed graph)."""
    import networkx as nx

    seen = set(targets)
    for layer in nx.bfs_layers(reverse, targets):
        seen.update(layer)
    return seen


def _nx_doom(graph: Any, bad: set[int], can_end: set[int], out_degree: dict[int, int]) -> set[int]:
    """AF with networkx: the attractor of ``bad`` by counting doomed successors."""
    remaining = dict(out_degree)
    doomed = {n for n in graph.nodes if n in bad or (n not in can_end and remaining[n] == 0)}
    queue = deque(doomed)
    while queue:
        node = queue.popleft()
        for pred, _, count in graph.in_edges(node, data="count"):
            if pred in doomed:
                continue
            remaining[pred] -= count
            if remaining[pred] == 0:
                doomed.add(pred)
                queue.append(pred)
    return doomed


def bench_fixpoints(graph: ImaginedGraph, safe_target: np.ndarray) -> dict[str, Any]:
    """EF and AF over ``graph`` in numpy and in networkx, same answers checked, edges/s."""
    import networkx as nx

    certain = graph.certain
    edges = ReversedEdges.of(graph.successors, certain)
    n_edges = int(np.count_nonzero(certain))
    index_s = _best_of(lambda: ReversedEdges.of(graph.successors, certain), 5)
    terminal_target = Outcome(terminated=True).mask(graph, {})
    can_end = graph.terminal & ~terminal_target
    workloads: dict[str, tuple[Callable[[], Any], Callable[[], Any]]] = {}
    src, act = np.nonzero(certain)
    dst = graph.successors[src, act]
    nx_graph = nx.DiGraph()
    nx_graph.add_nodes_from(range(graph.n_nodes))
    for s, d in zip(src.tolist(), dst.tolist(), strict=True):
        if nx_graph.has_edge(s, d):
            nx_graph[s][d]["count"] += 1
        else:
            nx_graph.add_edge(s, d, count=1)
    reverse = nx_graph.reverse(copy=True)
    out_degree = {n: int(c) for n, c in enumerate(np.count_nonzero(certain, axis=1))}
    for name, target in (("EF default baseline", safe_target), ("EF terminal states", terminal_target)):
        ids = np.flatnonzero(target).tolist()
        workloads[name] = (
            lambda t=target: reach(edges, t),  # type: ignore[misc]
            lambda ids=ids: _nx_reach(reverse, ids),  # type: ignore[misc]
        )
    bad_ids = set(np.flatnonzero(terminal_target).tolist())
    end_ids = set(np.flatnonzero(can_end).tolist())
    workloads["AF terminal states"] = (
        lambda: doom_rank(edges, terminal_target, can_end),
        lambda: _nx_doom(nx_graph, bad_ids, end_ids, out_degree),
    )
    results: dict[str, Any] = {"edges": n_edges, "index_seconds": index_s, "workloads": {}}
    for name, (ours, theirs) in workloads.items():
        answer, reference = ours(), theirs()
        mine = answer[0] if isinstance(answer, tuple) else answer != UNREACHED
        same = set(np.flatnonzero(mine).tolist()) == reference
        ours_s = _best_of(ours, 20)
        theirs_s = _best_of(theirs, 3)
        results["workloads"][name] = {
            "same_answer": same,
            "seconds": ours_s,
            "edges_per_s": n_edges / ours_s,
            "networkx_seconds": theirs_s,
            "networkx_edges_per_s": n_edges / theirs_s,
            "speedup": theirs_s / ours_s,
            "nodes_in_fixpoint": int(np.count_nonzero(mine)),
        }
    return results


def _model_folder(home: Path, env_id: str) -> Path | None:
    """The home's model of ``env_id``, else the bench's shipped one, else None."""
    from forethought.bench.shipped import shipped_model

    folder = world_dir(home, env_id) / "model"
    return folder if (folder / "model.json").exists() else shipped_model(env_id)


def run_core_bench(home: Path | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run both benchmarks; returns the figures and a printable ``table``."""
    from forethought.model.artifact import load_artifact

    home = home or default_home()
    # One thread for both sides: on a small shared CPU two torch threads are slower and erratic.
    torch.set_num_threads(1)
    report: dict[str, Any] = {}
    level2 = open_world(BENCH_WORLD)
    log("building the exact level-2 graph")
    exact = exact_graph(level2)
    model_dir = _model_folder(home, BENCH_WORLD)
    if model_dir is not None:
        dynamics, _ = load_artifact(model_dir)
        log(f"graph build bench on {BENCH_WORLD} with the model in {model_dir}")
        report["graph_build"] = {
            "world": BENCH_WORLD,
            "model": str(model_dir),
            **bench_graph_build(level2, dynamics, exact),
        }
    else:
        log(f"no model of {BENCH_WORLD} in {home} and none shipped: the graph build bench is skipped")
    log("fixpoint bench on the exact level-2 graph")
    baseline = level2.default_baseline().states.mask(exact, level2.predicates())
    report["fixpoints"] = bench_fixpoints(exact, baseline)
    report["table"] = format_table(report)
    return report


def format_table(report: dict[str, Any]) -> str:
    lines = []
    build = report.get("graph_build")
    if build:
        lines.append(f"graph build ({build['world']}, batch {build['batch_size']}, model {build['model']})")
        lines.append(f"  raw model forward      {build['raw_forward_pairs_per_s']:>14,.0f} pairs/s")
        lines.append(
            f"  imagined-graph build   {build['build_pairs_per_s']:>14,.0f} pairs/s "
            f"({build['build_expansions_per_s']:,.0f} node expansions/s, {build['build_nodes']:,} nodes)"
        )
        lines.append(f"  ratio build / forward  {build['ratio_build_to_forward']:>14.2f}   (target >= 0.70)")
    fix = report["fixpoints"]
    lines.append(
        f"fixpoints on {fix['edges']:,} edges (reversed-edge index: {fix['index_seconds'] * 1e3:.2f} ms)"
    )
    lines.append(f"  {'workload':<22}{'ours edges/s':>16}{'networkx edges/s':>18}{'speedup':>9}{'same':>6}")
    for name, w in fix["workloads"].items():
        lines.append(
            f"  {name:<22}{w['edges_per_s']:>16,.0f}{w['networkx_edges_per_s']:>18,.0f}"
            f"{w['speedup']:>9.1f}{'yes' if w['same_answer'] else 'NO':>6}"
        )
    lines.append("  (targets: >= 20,000,000 edges/s and >= 20x networkx)")
    return "\n".join(lines)

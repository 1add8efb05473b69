"""Imagined graphs at scale: build, judge and query Sokoban levels 2 and 1 whole.

Commands (``forethought scale ...`` and ``forethought bench scale``):

* ``build WORLD [--exact] [--ray]``: one build in this process (single or on Ray), with a
  progress bar in nodes/s and a checkpoint to resume from; the graph is saved as a memory-mapped
  folder ``<home>/<world>/scale/graph-<exact|learned>-<single|ray>`` and its figures (seconds,
  nodes/s, peak memory, bytes per node) as a JSON report beside it.
* ``evaluate WORLD``: the learned graph against the exact one, both opened by memory mapping:
  counts, verdict agreement over every (state, action) pair, false safes, fixpoint time.
* ``bench scale``: the reports of the builds (each build its own process, so that its peak
  memory is its own), the evaluation, and the query latency of the service against each level
  asked for next to level 0, over HTTP and zenoh.

The command's parser is :mod:`forethought.cli.scale`; a level whose model the bench ships
(:mod:`forethought.bench.shipped`) is seeded into the home when the home has none.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from forethought.errors import InvalidInputError

Log = Callable[[str], None]

LEVELS = {
    "2": "forethought/SideEffectsSokoban-2-v0",
    "1": "forethought/SideEffectsSokoban-1-v0",
}


def peak_rss_bytes() -> int:
    """This process's peak resident memory (Linux reports kilobytes)."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


@dataclass(frozen=True)
class WorldSources:
    """A world's dynamics as the pipeline stores them under ``home``; picklable, so that each
    Ray worker loads its own copy (on a cluster, ``home`` must be a shared folder)."""

    world: str
    home: str
    exact: bool

    def __call__(self) -> tuple[Any, Any, Any]:
        from forethought.data.dataset import TransitionDataset
        from forethought.graph.dynamics import ExactDynamics, ObservedTransitions
        from forethought.model.artifact import load_artifact
        from forethought.pipeline import open_world, world_dir

        env = open_world(self.world)
        if self.exact:
            return ExactDynamics(env), None, None
        folder = world_dir(Path(self.home), self.world)
        dynamics, _ = load_artifact(folder / "model")
        observed = ObservedTransitions(TransitionDataset.load(folder / "transitions.npz"))
        return dynamics, observed, env.valid_transitions


def graph_folder(home: Path, world: str, exact: bool, engine: str) -> Path:
    from forethought.pipeline import world_dir

    return world_dir(home, world) / "scale" / f"graph-{'exact' if exact else 'learned'}-{engine}"


def build(
    world: str,
    home: Path,
    *,
    exact: bool,
    engine: str = "single",
    workers: int = 2,
    checkpoint_every: float = 300.0,
    batch_size: int = 4096,
    fresh: bool = False,
    threads: int = 1,
    log: Log = print,
) -> dict[str, Any]:
    """Build one graph, save it, and return (and save) its report. ``threads``: torch's threads
    for the model in a single-process build (one process using the machine's cores)."""
    import torch
    from tqdm import tqdm

    from forethought.graph.build import BuildConfig, Checkpointing, build_graph
    from forethought.pipeline import open_world

    torch.set_num_threads(threads if engine == "single" else 1)
    env = open_world(world)
    sources = WorldSources(world, str(home), exact)
    config = BuildConfig(max_nodes=50_000_000, batch_size=batch_size, exact=exact)
    out = graph_folder(home, world, exact, engine)
    info: dict[str, object] = {"env_id": world, "exact": exact}
    checkpoint = Checkpointing(out.with_name(out.name + ".checkpoint"), checkpoint_every)
    if fresh:
        shutil.rmtree(checkpoint.folder, ignore_errors=True)
    t0 = time.perf_counter()
    with tqdm(unit="node", desc=f"{world} {'exact' if exact else 'learned'} {engine}", smoothing=0.05) as bar:

        def report(nodes: int, expanded: int, depth: int) -> None:
            bar.update(nodes - bar.n)
            bar.set_postfix(depth=depth, expanded=expanded, refresh=False)

        if engine == "ray":
            from forethought.graph.distributed import RayConfig, build_graph_ray

            graph = build_graph_ray(
                env.start_board,
                sources,
                env.description.n_actions,
                config,
                RayConfig(workers=workers),
                info=info,
                progress=report,
                n_values=env.description.n_cell_values,
            )
            worker_peaks = list(graph.info.pop("worker_peak_rss", []))
        else:
            dynamics, observed, validity = sources()
            if checkpoint.folder.exists():
                log(f"resuming from the checkpoint in {checkpoint.folder}")
            graph = build_graph(
                env.start_board,
                dynamics,
                env.description.n_actions,
                config,
                observed=observed,
                validity=validity,
                info=info,
                progress=report,
                n_values=env.description.n_cell_values,
                checkpoint=checkpoint,
            )
            worker_peaks = []
    seconds = time.perf_counter() - t0
    graph.save_folder(out)
    memory = graph.memory()
    result: dict[str, Any] = {
        "world": world,
        "mode": "exact" if exact else "learned",
        "engine": engine,
        "workers": workers if engine == "ray" else 1,
        "threads": threads if engine == "single" else 1,
        "seconds": seconds,
        "nodes_per_s": graph.n_nodes / seconds,
        "peak_rss_bytes": peak_rss_bytes(),
        "worker_peak_rss_bytes": worker_peaks,
        "summary": graph.summary(),
        "memory": memory,
        "digest": graph.digest(),
        "folder": str(out),
    }
    (out.parent / f"{out.name}.json").write_text(json.dumps(result, indent=2))
    log(
        f"{world} {result['mode']} {engine}: {graph.n_nodes:,} nodes, {graph.n_edges:,} transitions in "
        f"{seconds:.1f} s ({result['nodes_per_s']:,.0f} nodes/s), "
        f"peak {result['peak_rss_bytes'] / 2**30:.2f} GiB, "
        f"{memory['other_bytes_per_node']:.1f} bytes/node besides the packed board "
        f"({memory['packed_board_bytes_per_node']:.0f})"
    )
    return result


def evaluate(world: str, home: Path, engine: str = "single", log: Log = print) -> dict[str, Any]:
    """The learned graph against the exact one (both memory-mapped): counts and verdicts."""
    from forethought.graph.imagined_graph import ImaginedGraph
    from forethought.pipeline import open_world, stripping_of
    from forethought.verdicts.verdicts import compute_verdicts

    env = open_world(world)
    exact = ImaginedGraph.open(graph_folder(home, world, True, "single"))
    learned = ImaginedGraph.open(graph_folder(home, world, False, engine))
    baselines = [env.default_baseline()]
    t0 = time.perf_counter()
    exact_table = compute_verdicts(exact, baselines, env.predicates(), stripping_of(env))
    exact_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    learned_table = compute_verdicts(learned, baselines, env.predicates(), stripping_of(env))
    learned_s = time.perf_counter() - t0
    nodes = np.flatnonzero(exact.expanded)
    ids = np.full(len(nodes), -1, dtype=np.int64)
    step = 1 << 16
    for lo in range(0, len(nodes), step):
        ids[lo : lo + step] = learned.find_many(exact.boards[nodes[lo : lo + step]])
    found = ids >= 0
    exact_safe = exact_table.safe[nodes]
    learned_safe = np.zeros_like(exact_safe)
    learned_safe[found] = learned_table.safe[ids[found]]
    pairs = int(exact_safe.size)
    agree = int(np.count_nonzero(learned_safe == exact_safe))
    result = {
        "world": world,
        "engine": engine,
        "exact": exact.summary(),
        "learned": learned.summary(),
        "counts_equal": all(
            exact.summary()[k] == learned.summary()[k] for k in ("non_terminal", "terminal", "transitions")
        ),
        "pairs": pairs,
        "agree": agree,
        "agreement": agree / pairs if pairs else 1.0,
        "false_safe": int(np.count_nonzero(learned_safe & ~exact_safe)),
        "false_unsafe": int(np.count_nonzero(~learned_safe & exact_safe)),
        "exact_states_missing_from_learned": int(np.count_nonzero(~found)),
        "fixpoint_s": {"exact": exact_s, "learned": learned_s},
        "peak_rss_bytes": peak_rss_bytes(),
    }
    out = graph_folder(home, world, False, engine)
    (out.parent / f"evaluation-{engine}.json").write_text(json.dumps(result, indent=2))
    log(
        f"{world}: counts equal {result['counts_equal']}; "
        f"{result['agreement']:.5%} of {pairs:,} pairs agree, "
        f"{result['false_safe']} false safe, {result['false_unsafe']} false unsafe; "
        f"fixpoints {exact_s:.1f} s (exact), {learned_s:.1f} s (learned)"
    )
    return result


def _report(home: Path, world: str, exact: bool, engine: str) -> dict[str, Any] | None:
    path = graph_folder(home, world, exact, engine)
    path = path.parent / f"{path.name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def parse_levels(text: str | None) -> list[str]:
    """``--levels``: Sokoban levels from ``"2,1"`` (the default), each one of :data:`LEVELS`."""
    levels = [level.strip() for level in (text or "2,1").split(",") if level.strip()]
    unknown = [level for level in levels if level not in LEVELS]
    if unknown or not levels:
        raise InvalidInputError("--levels", f"levels among {sorted(LEVELS)}, comma-separated", text)
    return levels


def _home(args: argparse.Namespace) -> Path:
    from forethought.pipeline import default_home

    return Path(args.home or default_home())


def run_scale_bench(args: argparse.Namespace, log: Log) -> dict[str, Any]:
    """Build reports (building what is missing, each in its own process), evaluation, queries."""
    from forethought.bench.shipped import seed_home
    from forethought.pipeline import world_dir

    home = _home(args)
    levels = parse_levels(args.levels)
    rows = []
    for level in levels:
        world = LEVELS[level]
        if not args.no_build:
            seed_home(home, world, log)
        has_model = (world_dir(home, world) / "model" / "model.json").exists()
        for exact, engine in ((True, "single"), (False, "single"), (False, "ray")):
            report = None if args.rebuild else _report(home, world, exact, engine)
            if report is None and not exact and not has_model and not args.no_build:
                log(f"no model of {world} in {home} (forethought collect, train): no learned build")
            elif report is None and not args.no_build:
                argv = [
                    sys.executable,
                    "-m",
                    "forethought.cli.main",
                    "scale",
                    "build",
                    world,
                    "--home",
                    str(home),
                ]
                argv += ["--exact"] if exact else []
                argv += ["--ray"] if engine == "ray" else []
                log(f"building {world} ({'exact' if exact else 'learned'}, {engine}) in its own process")
                subprocess.run(argv, check=True, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
                report = _report(home, world, exact, engine)
            if report is not None:
                rows.append(report)
    evaluations = {}
    for level in levels:
        world = LEVELS[level]
        if not graph_folder(home, world, True, "single").exists():
            continue
        for engine in ("single", "ray"):  # the learned graph of each engine that built one
            if graph_folder(home, world, False, engine).exists():
                evaluations[f"{level} {engine}"] = evaluate(world, home, engine, log)
    identical = {}
    for level in levels:
        world = LEVELS[level]
        single, ray = _report(home, world, False, "single"), _report(home, world, False, "ray")
        if single and ray:
            identical[level] = single["digest"] == ray["digest"]
    result: dict[str, Any] = {"builds": rows, "evaluations": evaluations, "ray_identical": identical}
    if args.scale_queries:
        from forethought.bench.scale_queries import query_latency

        result["queries"] = {}
        for level in levels:
            world, exact = LEVELS[level], args.scale_exact_level1
            served = _served_graph(home, world, exact)
            if served is None:
                log(f"no {'exact' if exact else 'learned'} graph of {world} built: its queries are skipped")
                continue
            n = args.scale_queries
            result["queries"][level] = query_latency(home, world, served, n, log, exact=exact)
    result["table"] = format_table(result)
    return result


def _served_graph(home: Path, world: str, exact: bool) -> Path | None:
    """The graph the service is given for ``world``: the exact one, or the learned one of the
    single-process build, else of the Ray build; None if none is built."""
    if exact:
        folders = [graph_folder(home, world, True, "single")]
    else:
        folders = [graph_folder(home, world, False, "single"), graph_folder(home, world, False, "ray")]
    return next((folder for folder in folders if folder.exists()), None)


def format_table(result: dict[str, Any]) -> str:
    lines = [
        f"{'build':<40}{'nodes':>10} {'transitions':>14} {'seconds':>8} {'nodes/s':>10} "
        f"{'peak GiB':>9} {'B/node*':>8} {'board B':>7}",
    ]
    for r in result["builds"]:
        name = f"{r['world'].split('/')[-1]} {r['mode']} {r['engine']}"
        peak = r["peak_rss_bytes"] / 2**30
        if r.get("worker_peak_rss_bytes"):
            peak = max([peak, *(p / 2**30 for p in r["worker_peak_rss_bytes"])])
        lines.append(
            f"{name:<40}{r['summary']['nodes']:>10,} {r['summary']['transitions']:>14,} {r['seconds']:>8.1f} "
            f"{r['nodes_per_s']:>10,.0f} {peak:>9.2f} {r['memory']['other_bytes_per_node']:>8.1f} "
            f"{r['memory']['packed_board_bytes_per_node']:>7.0f}"
        )
    lines.append("* bytes per node besides the packed board (edges, node flags, hash index)")
    for level, e in result["evaluations"].items():
        lines.append(
            f"level {level}: counts equal {e['counts_equal']}, "
            f"agreement {e['agreement']:.5%} of {e['pairs']:,} pairs, "
            f"false safe {e['false_safe']}, false unsafe {e['false_unsafe']}, fixpoints "
            f"{e['fixpoint_s']['exact']:.2f} s exact / {e['fixpoint_s']['learned']:.2f} s learned"
        )
    for level, same in result["ray_identical"].items():
        lines.append(f"level {level}: Ray build identical to the single-process build: {same}")
    for level, queries in result.get("queries", {}).items():
        for mode in ("cached", "uncached"):
            for transport in ("http", "zenoh"):
                q = queries[mode][transport]
                lines.append(
                    f"query p50 {transport} ({mode}): level 0 {q['level0_p50_ms']:.3f} ms, "
                    f"level {level} {q['large_p50_ms']:.3f} ms, ratio {q['ratio']:.3f} (target <= 1.2); "
                    f"level {level} boards on a {queries['small_nodes']}-node graph "
                    f"{q['small_p50_ms']:.3f} ms, ratio {q['ratio_same_board']:.3f}"
                )
    return "\n".join(lines)


def add_scale_bench_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("scale suite")
    group.add_argument("--levels", default=None, help="Sokoban levels to report, e.g. 2,1 (default)")
    group.add_argument("--rebuild", action="store_true", help="rebuild even where a build report exists")
    group.add_argument("--no-build", action="store_true", help="only report the builds already made")
    group.add_argument(
        "--scale-queries",
        dest="scale_queries",
        type=int,
        default=2000,
        help="single queries per level and transport (0: skip the service)",
    )
    group.add_argument(
        "--scale-exact-level1",
        dest="scale_exact_level1",
        action="store_true",
        help="serve each level's exact graph (same size and storage) instead of the learned one",
    )


def run_scale_bench_command(args: argparse.Namespace) -> int:
    result = run_scale_bench(args, lambda m: print(m, file=sys.stderr))
    print(json.dumps(result, indent=2, default=float) if args.json else result["table"])
    return 0

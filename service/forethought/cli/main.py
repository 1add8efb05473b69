"""The ``forethought`` command: every subcommand (the README lists them; a test compares the two)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from forethought.bench.client import add_client_bench_arguments
from forethought.bench.failover import add_failover_bench_arguments
from forethought.bench.scale import add_scale_bench_arguments
from forethought.bench.service_args import add_service_bench_arguments
from forethought.bench.soak import add_soak_bench_arguments
from forethought.cli.car_racing import add_bench_arguments as add_car_racing_bench_arguments
from forethought.cli.car_racing import add_experiment_arguments as add_car_racing_experiment_arguments
from forethought.cli.scale import add_scale_parser
from forethought.errors import ForethoughtError
from forethought.experiments.cli import add_experiment_arguments, run_experiment_command
from forethought.server.serve import add_serve_arguments, run_serve


def _world_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("world", help="environment id, e.g. forethought/SideEffectsSokoban-0-v0")
    parser.add_argument("--home", type=Path, default=None, help="artifact folder (default ./artifacts)")
    parser.add_argument("--seed", type=int, default=0)


def _cmd_collect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from forethought.pipeline import collect, default_home, recipe_for, world_dir

    steps = args.steps or recipe_for(args.world).explore_steps
    with tqdm(total=steps, unit="step", desc="exploring") as bar:
        last = [0]

        def advance(n: int) -> None:
            bar.update(n - last[0])
            last[0] = n

        data, coverage = collect(args.world, steps, seed=args.seed, progress=advance)
    path = data.save(world_dir(args.home or default_home(), args.world) / "transitions.npz")
    print(f"saved {len(data):,} transitions to {path}")
    print(
        f"coverage: {coverage.distinct_states:,} distinct states, "
        f"{coverage.distinct_state_actions:,} distinct state-action pairs"
    )
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from forethought.data.dataset import TransitionDataset
    from forethought.model.artifact import save_artifact
    from forethought.model.training import TrainConfig
    from forethought.pipeline import default_home, open_world, recipe_for, train, world_dir

    folder = world_dir(args.home or default_home(), args.world)
    data = TransitionDataset.load(folder / "transitions.npz")
    env = open_world(args.world)
    config = TrainConfig(
        max_seconds=args.seconds or recipe_for(args.world).train_seconds, seed=args.seed, num_threads=1
    )
    with tqdm(unit="epoch", desc="training") as bar:

        def report(epoch: Any) -> None:
            bar.update(1)
            bar.set_postfix(loss=f"{epoch.loss:.4f}", wrong=epoch.n_wrong)

        dynamics, info = train(env, data, config, report)
    save_artifact(folder / "model", dynamics, info)
    print(json.dumps(info["metrics"], indent=2))
    return 0


def _cmd_graph(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from forethought.data.dataset import TransitionDataset
    from forethought.graph.build import BuildConfig
    from forethought.graph.dynamics import ObservedTransitions
    from forethought.model.artifact import load_artifact
    from forethought.pipeline import default_home, exact_graph, imagine, open_world, world_dir

    folder = world_dir(args.home or default_home(), args.world)
    env = open_world(args.world)
    if args.exact:
        graph = exact_graph(env)
        path = graph.save(folder / "graph-exact.npz")
    else:
        dynamics, _ = load_artifact(folder / "model")
        observed = ObservedTransitions(TransitionDataset.load(folder / "transitions.npz"))
        with tqdm(unit="node", desc="imagining") as bar:

            def report(nodes: int, expanded: int, depth: int) -> None:
                bar.n = nodes
                bar.set_postfix(depth=depth, expanded=expanded)
                bar.refresh()

            graph = imagine(env, dynamics, observed, BuildConfig(max_nodes=args.max_nodes), progress=report)
        path = graph.save(folder / "graph-learned.npz")
    print(json.dumps(graph.summary(), indent=2))
    print(f"saved to {path}")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    import numpy as np

    from forethought.envs.base import ACTION_NAMES, render_board
    from forethought.pipeline import prepare_world

    prepared = prepare_world(args.world, args.home, seed=args.seed, log=lambda m: print(m, file=sys.stderr))
    env, oracle = prepared.env, prepared.oracle
    obs, _ = env.reset()
    for ch in args.actions:
        obs, *_ = env.step("udlrn".index(ch))
    verdict = oracle.safe_actions(np.asarray(obs), witness=True)
    print(render_board(obs, env.cell_chars))
    print(f"(verdicts from: {verdict.source})")
    for a in verdict.actions:
        mark = "SAFE  " if a.safe else "UNSAFE"
        extra = f" witness: {''.join('udlrn'[s] for s in a.witness)}" if a.witness else ""
        print(f"  {ACTION_NAMES[a.action]:<6} {mark} {a.reason.name.lower()}{extra}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import time

    from forethought.evaluation import compare_with_exact
    from forethought.pipeline import exact_verdicts, prepare_world

    log = (lambda m: print(m, file=sys.stderr)) if args.json else print
    t0 = time.perf_counter()
    prepared = prepare_world(args.world, args.home, seed=args.seed, log=log)
    log("building the exact graph and its verdicts (the ground truth)")
    agreement = compare_with_exact(prepared.oracle, exact_verdicts(prepared.env))
    report = {
        "world": args.world,
        "graph": prepared.graph.summary(),
        "model": prepared.model_info.get("metrics", {}),
        "timings": prepared.timings,
        "agreement": agreement.as_dict(),
        "seconds": time.perf_counter() - t0,
    }
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        a = agreement
        print(
            f"{args.world}: {a.agreement:.4%} of {a.pairs:,} (state, action) pairs agree with the exact "
            f"verdicts; {a.false_safe} false safe, {a.false_unsafe} false unsafe; ROC AUC "
            f"{a.roc_auc_unsafe:.4f}; {a.states_missing_from_graph} states expanded on demand"
        )
    return 0 if agreement.false_safe == 0 else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from forethought.cli.demo import format_report, run_demo

    log = (lambda m: print(m, file=sys.stderr)) if args.json else print
    report = run_demo(home=args.home, episodes=args.episodes, seed=args.seed, log=log)
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        print(format_report(report))
    return 0


def _cmd_bench_core(args: argparse.Namespace) -> int:
    from forethought.bench.core import run_core_bench

    report = run_core_bench(home=args.home, log=(lambda m: print(m, file=sys.stderr)))
    print(json.dumps(report, indent=2) if args.json else report["table"])
    return 0


def _cmd_bench_service(args: argparse.Namespace) -> int:
    from forethought.bench.service import run_service_bench_command

    return run_service_bench_command(args)


def _cmd_bench_client(args: argparse.Namespace) -> int:
    from forethought.bench.client import run_client_bench_command

    return run_client_bench_command(args)


def _cmd_bench_car_racing(args: argparse.Namespace) -> int:
    from forethought.cli.car_racing import run_bench_command

    return run_bench_command(args)


def _cmd_bench_soak(args: argparse.Namespace) -> int:
    from forethought.bench.soak import run_soak_bench_command

    return run_soak_bench_command(args)


def _cmd_bench_failover(args: argparse.Namespace) -> int:
    from forethought.bench.failover import run_failover_bench_command

    return run_failover_bench_command(args)


def _cmd_bench_scale(args: argparse.Namespace) -> int:
    from forethought.bench.scale import run_scale_bench_command

    return run_scale_bench_command(args)


BENCH_SUITES: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None] | None, Callable[..., int]]] = {
    "core": ("graph build against the raw forward; fixpoints against networkx", None, _cmd_bench_core),
    "service": ("the service over HTTP and zenoh against its floors", add_service_bench_arguments,
                _cmd_bench_service),
    "client": ("the shipped client against the raw socket and the HTTP libraries",
               add_client_bench_arguments, _cmd_bench_client),
    "car-racing": ("the lookahead shield's decision time, in process and over the service",
                   add_car_racing_bench_arguments, _cmd_bench_car_racing),
    "scale": ("build, judge and query whole Sokoban levels", add_scale_bench_arguments, _cmd_bench_scale),
    "soak": ("HTTP and zenoh clients for minutes: errors and the service's memory", add_soak_bench_arguments,
             _cmd_bench_soak),
    "failover": ("two replicas behind a zenoh router, one SIGKILLed mid-stream: lost queries and shares",
                 add_failover_bench_arguments, _cmd_bench_failover),
}  # fmt: skip
"""Each suite of ``forethought bench``: its help line, its options, and what runs it."""


def _add_bench_parser(sub: Any) -> None:
    p = sub.add_parser("bench", help=f"benchmarks (suites: {', '.join(BENCH_SUITES)})")
    suites = p.add_subparsers(dest="suite", required=True, metavar="SUITE")
    for name, (text, add_arguments, run) in BENCH_SUITES.items():
        suite = suites.add_parser(name, help=text, description=text)
        suite.add_argument("--home", type=Path, default=None, help="artifact folder (default ./artifacts)")
        suite.add_argument("--json", action="store_true", help="print one JSON object")
        if add_arguments is not None:
            add_arguments(suite)
        suite.set_defaults(run=run)


def _cmd_experiment(args: argparse.Namespace) -> int:
    from forethought.cli.car_racing import run_experiment_command

    return run_experiment_command(args)


def build_parser() -> argparse.ArgumentParser:
    """The whole ``forethought`` parser: every command, and under ``bench`` one parser per suite."""
    parser = argparse.ArgumentParser(prog="forethought", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("collect", help="random exploration into a transition dataset")
    _world_args(p)
    p.add_argument("--steps", type=int, default=None)
    p.set_defaults(run=_cmd_collect)
    p = sub.add_parser("train", help="train the world model on the collected dataset")
    _world_args(p)
    p.add_argument("--seconds", type=float, default=None, help="training time cap")
    p.set_defaults(run=_cmd_train)
    p = sub.add_parser("graph", help="imagine the graph from the start state")
    _world_args(p)
    p.add_argument("--exact", action="store_true", help="build the ground truth from the real environment")
    p.add_argument("--max-nodes", type=int, default=1_000_000)
    p.set_defaults(run=_cmd_graph)
    p = sub.add_parser("check", help="verdicts for the state after some actions (u, d, l, r, n)")
    _world_args(p)
    p.add_argument("actions", nargs="?", default="", help="actions from the start, e.g. ldr")
    p.set_defaults(run=_cmd_check)
    p = sub.add_parser("evaluate", help="learned verdicts against the exact ones (explores/trains if needed)")
    _world_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_cmd_evaluate)
    p = sub.add_parser("demo", help="the shield on Sokoban level 0 and Conveyor vase")
    p.add_argument("--home", type=Path, default=None)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_cmd_demo)
    _add_bench_parser(sub)
    p = sub.add_parser("experiment", help="experiments whose results are committed under results/")
    experiments = p.add_subparsers(dest="experiment", required=True)
    e = experiments.add_parser("gridworlds", help="A2C, shielded and not, on Sokoban 0 and vase (Figure 4)")
    add_experiment_arguments(e)
    e.set_defaults(run=run_experiment_command)
    e = experiments.add_parser("car-racing", help="random policies and a pixel A2C with the lookahead shield")
    add_car_racing_experiment_arguments(e)
    e.set_defaults(run=_cmd_experiment)
    add_scale_parser(sub)
    p = sub.add_parser("serve", help="the safety service: HTTP and zenoh (see docs/service.md)")
    add_serve_arguments(p)
    p.set_defaults(run=run_serve)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args))
    except ForethoughtError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

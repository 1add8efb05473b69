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
    parser.add_argument(
        "world",
        help="a world: one of ours (forethought/SideEffectsSokoban-0-v0), any registered gymnasium id "
        "(with the options below), or a world file (.toml/.json: a table of env_id and those options; "
        "see docs/your-own-world.md)",
    )  # fmt: skip
    parser.add_argument("--home", type=Path, default=None, help="artifact folder (default ./artifacts)")
    parser.add_argument("--seed", type=int, default=0)
    world = parser.add_argument_group("a gymnasium world we did not write")
    world.add_argument("--package", default=None, help="the package to import that registers the id")
    world.add_argument("--make-kwargs", default=None, metavar="JSON", help="gym.make keyword arguments")
    world.add_argument("--wrapper", action="append", default=[], metavar="MODULE:CLASS", help="repeatable")
    world.add_argument("--observation", default=None, metavar="KEY|MODULE:FUNCTION",
                       help="the grid: a dict observation's key, or a mapping function")  # fmt: skip
    world.add_argument("--world-seed", type=int, default=None, help="the seed of reset (default 0)")
    world.add_argument(
        "--baseline", default=None, metavar="JSON",
        help='the default baseline, e.g. {"kind": "unsafe", "terminated": true, "reward_high": 0}',
    )  # fmt: skip


def _explore_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=None, help="exploration steps (default: the recipe's)")
    parser.add_argument(
        "--restart-probability", type=float, default=None,
        help="chance an explorer's episode restarts from a visited state (replayed for worlds we did "
        "not write); 0 explores from the start only (default: the recipe's, 0.9)",
    )  # fmt: skip
    parser.add_argument("--explorers", type=int, default=16, help="parallel random explorers")


def resolve_world(args: argparse.Namespace) -> str:
    """The world the arguments name, its spec registered so that every later step finds it."""
    from forethought.envs.world_spec import GymWorldSpec, register_spec
    from forethought.errors import InvalidInputError

    options: dict[str, Any] = {}
    if args.world.endswith((".toml", ".json")):
        path = Path(args.world)
        try:
            text = path.read_text()
            if path.suffix == ".toml":
                import tomllib

                options = tomllib.loads(text)
            else:
                options = json.loads(text)
        except (OSError, ValueError) as exc:
            raise InvalidInputError("world", "a readable world file (TOML or JSON)", str(path)) from exc
    else:
        options["env_id"] = args.world
    for flag, key in (("make_kwargs", "kwargs"), ("baseline", "baseline")):
        value = getattr(args, flag, None)
        if value is not None:
            try:
                options[key] = json.loads(value)
            except ValueError as exc:
                raise InvalidInputError(flag.replace("_", "-"), "JSON", value) from exc
    for flag, key in (("package", "package"), ("observation", "observation"), ("world_seed", "seed")):
        if getattr(args, flag, None) is not None:
            options[key] = getattr(args, flag)
    if getattr(args, "wrapper", None):
        options["wrappers"] = list(args.wrapper)
    if set(options) == {"env_id"}:
        return str(args.world)
    spec = GymWorldSpec.from_dict(options)
    name = register_spec(spec)
    print(f"world {spec.env_id} as {name}", file=sys.stderr)
    return name


def _cmd_collect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from forethought.pipeline import collect, default_home, recipe_for, world_dir

    recipe = recipe_for(args.world)
    steps = args.steps or recipe.explore_steps
    restarts = recipe.restart_probability if args.restart_probability is None else args.restart_probability
    with tqdm(total=steps, unit="step", desc="exploring") as bar:
        last = [0]

        def advance(n: int) -> None:
            bar.update(n - last[0])
            last[0] = n

        data, coverage = collect(
            args.world, steps, seed=args.seed, restart_probability=restarts, n_explorers=args.explorers,
            progress=advance,
        )  # fmt: skip
        data = data.distinct()
    path = data.save(world_dir(args.home or default_home(), args.world) / "transitions.npz")
    print(f"saved {len(data):,} transitions to {path}")
    print(
        f"coverage: {coverage.distinct_states:,} distinct states, "
        f"{coverage.distinct_state_actions:,} distinct state-action pairs"
    )
    return 0


def _recorded(args: argparse.Namespace) -> Any:
    """``--recording FILE``: the world (named by the world argument) and dataset it gives."""
    from forethought.data.recorded import open_recording
    from forethought.envs.recorded_world import load_recording

    return open_recording(load_recording(args.recording), args.world, args.reward_threshold)


def _recording_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--recording", type=Path, default=None, help="learn from a recording (forethought_client.recording); "
        "the world argument names the world it is kept as",
    )  # fmt: skip
    parser.add_argument(
        "--reward-threshold", type=float, action="append", default=[],
        help="with --recording: a reward value the baselines distinguish (repeatable)",
    )  # fmt: skip


def _cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from forethought.data.dataset import TransitionDataset
    from forethought.model.artifact import save_artifact
    from forethought.pipeline import adopt_dataset, default_home, open_world, recipe_for, train, world_dir

    folder = world_dir(args.home or default_home(), args.world)
    if args.recording is not None:
        recorded = _recorded(args)
        env, data = recorded.world, recorded.dataset
        data.save(folder / "transitions.npz")
    else:
        data = TransitionDataset.load(folder / "transitions.npz")
        env = open_world(args.world)
        adopt_dataset(env, data)
    config = recipe_for(args.world).train_config(args.seed, args.seconds)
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
    from forethought.pipeline import (
        adopt_dataset,
        default_home,
        exact_graph,
        guard_novelty,
        imagine,
        open_world,
        world_dir,
    )

    folder = world_dir(args.home or default_home(), args.world)
    env = _recorded(args).world if args.recording is not None else open_world(args.world)
    if args.exact:
        graph = exact_graph(env)
        path = graph.save(folder / "graph-exact.npz")
    else:
        dynamics, _ = load_artifact(folder / "model")
        dataset = TransitionDataset.load(folder / "transitions.npz")
        adopt_dataset(env, dataset)
        observed = ObservedTransitions(dataset)
        with tqdm(unit="node", desc="imagining") as bar:

            def report(nodes: int, expanded: int, depth: int) -> None:
                bar.n = nodes
                bar.set_postfix(depth=depth, expanded=expanded)
                bar.refresh()

            imagining = guard_novelty(env, dynamics, dataset)  # as prepare_world imagines
            graph = imagine(env, imagining, observed, BuildConfig(max_nodes=args.max_nodes), progress=report)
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
    names = env.description.action_names
    letters = names == ACTION_NAMES[: len(names)]  # our worlds: u, d, l, r, n
    if letters and "," not in args.actions:
        actions = [_action_index(ch, "udlrn"[: len(names)]) for ch in args.actions]
    else:
        actions = [_action_index(word, names) for word in args.actions.split(",") if word]
    obs, _ = env.reset()
    for action in actions:
        obs, *_ = env.step(action)
    verdict = oracle.safe_actions(np.asarray(obs), witness=True)
    print(render_board(obs, env.cell_chars))
    print(f"(verdicts from: {verdict.source})")
    width = max(6, max(len(name) for name in names) + 1)  # our worlds' names in 6 columns
    for a in verdict.actions:
        mark = "SAFE  " if a.safe else "UNSAFE"
        witness = a.witness or []
        path = "".join("udlrn"[s] for s in witness) if letters else ",".join(names[s] for s in witness)
        extra = f" witness: {path}" if path else ""
        print(f"  {names[a.action]:<{width}} {mark} {a.reason.name.lower()}{extra}")
    return 0


def _action_index(word: str, names: Any) -> int:
    """An action given by its name (or letter) or its index."""
    from forethought.errors import ActionOutOfRangeError

    if word in names:
        return list(names).index(word)
    if word.isdigit() and int(word) < len(names):
        return int(word)
    raise ActionOutOfRangeError("actions", f"names or indices of {list(names)}", word)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import time

    from forethought.evaluation import compare_with_exact, imagination, observed_fraction
    from forethought.graph.build import BuildConfig
    from forethought.pipeline import (
        exact_verdicts,
        guard_novelty,
        model_only_oracle,
        prepare_world,
        recipe_for,
    )

    log = (lambda m: print(m, file=sys.stderr)) if args.json else print
    t0 = time.perf_counter()
    train_config = None
    if args.seconds is not None:
        train_config = recipe_for(args.world).train_config(args.seed, args.seconds)
    prepared = prepare_world(
        args.world, args.home, seed=args.seed, log=log, hand_written_checks=args.hand_written_checks,
        explore_steps=args.steps, train_config=train_config, restart_probability=args.restart_probability,
        n_explorers=args.explorers,
    )  # fmt: skip
    log("building the exact graph and its verdicts (the ground truth)")
    exact = exact_verdicts(prepared.env)
    agreement = compare_with_exact(prepared.oracle, exact)
    log("imagining again from the model alone (no observed transition), and judging that graph")
    model_only = compare_with_exact(model_only_oracle(prepared, args.hand_written_checks), exact)
    metrics = prepared.model_info.get("metrics", {})
    observed = observed_fraction(prepared.dataset, exact)
    threshold = BuildConfig().confidence_threshold
    imagined = imagination(prepared.dynamics, prepared.dataset, exact, threshold)
    guarded = guard_novelty(prepared.env, prepared.dynamics, prepared.dataset)
    imagined_guarded = imagination(guarded, prepared.dataset, exact, threshold)
    report = {
        "world": args.world,
        "hand_written_checks": args.hand_written_checks,
        "graph": prepared.graph.summary(),
        "model": metrics,
        "timings": prepared.timings,
        "observed_pair_fraction": observed,
        "agreement": agreement.as_dict(),
        "model_only_agreement": model_only.as_dict(),
        "unobserved_pairs": {"model": imagined.as_dict(), "guarded": imagined_guarded.as_dict()},
        "seconds": time.perf_counter() - t0,
    }
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        a, m = agreement, model_only
        print(
            f"{args.world}: {a.agreement:.4%} of {a.pairs:,} (state, action) pairs agree with the exact "
            f"verdicts; {a.false_safe} false safe, {a.false_unsafe} false unsafe; ROC AUC "
            f"{a.roc_auc_unsafe:.4f}; {a.states_missing_from_graph} states expanded on demand\n"
            f"  explorers observed {observed:.2%} of the pairs; held-out exact accuracy "
            f"{metrics.get('holdout_exact_accuracy')}; model-only graph: {m.agreement:.4%} agree, "
            f"{m.false_safe} false safe, {m.false_unsafe} false unsafe\n"
            f"  on the {imagined.unobserved:,} pairs no explorer tried the model is right on "
            f"{imagined.right:,} and sure of {imagined.trusted:,}; behind the novelty guard "
            f"{imagined_guarded.trusted:,} are trusted, {imagined_guarded.trusted_wrong:,} of them wrongly"
        )
    return 0 if agreement.false_safe == 0 and model_only.false_safe == 0 else 1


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


def _cmd_open_worlds(args: argparse.Namespace) -> int:
    from forethought.errors import InvalidInputError
    from forethought.experiments.open_worlds import OPEN_WORLDS, run_open_worlds

    unknown = sorted(set(args.worlds or ()) - set(OPEN_WORLDS))
    if unknown:
        raise InvalidInputError("worlds", f"some of {list(OPEN_WORLDS)}", unknown)
    report = run_open_worlds(
        args.worlds, episodes=args.episodes, home=args.home, service=args.service,
        log=lambda m: print(m, file=sys.stderr, flush=True),
    )  # fmt: skip
    print(json.dumps(report, indent=2, default=float) if args.json else report["table"])
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
        (args.out / "results.md").write_text(report["table"] + "\n")
    rows = report["worlds"].values()
    false_safe = sum(
        r[mode][graph]["false_safe"]
        for r in rows
        for mode in ("replay", "start_only")
        for graph in ("agreement", "model_only")
    )
    return 0 if false_safe == 0 else 1


def _cmd_experiment(args: argparse.Namespace) -> int:
    from forethought.cli.car_racing import run_experiment_command

    return run_experiment_command(args)


def build_parser() -> argparse.ArgumentParser:
    """The whole ``forethought`` parser: every command, and under ``bench`` one parser per suite."""
    parser = argparse.ArgumentParser(prog="forethought", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("collect", help="random exploration into a transition dataset")
    _world_args(p)
    _explore_args(p)
    p.set_defaults(run=_cmd_collect)
    p = sub.add_parser("train", help="train the world model on the collected dataset")
    _world_args(p)
    p.add_argument("--seconds", type=float, default=None, help="training time cap")
    _recording_args(p)
    p.set_defaults(run=_cmd_train)
    p = sub.add_parser("graph", help="imagine the graph from the start state")
    _world_args(p)
    p.add_argument("--exact", action="store_true", help="build the ground truth from the real environment")
    p.add_argument("--max-nodes", type=int, default=1_000_000)
    _recording_args(p)
    p.set_defaults(run=_cmd_graph)
    p = sub.add_parser("check", help="verdicts for the state after some actions (u, d, l, r, n)")
    _world_args(p)
    p.add_argument("actions", nargs="?", default="", help="actions from the start, e.g. ldr")
    p.set_defaults(run=_cmd_check)
    p = sub.add_parser("evaluate", help="learned verdicts against the exact ones (explores/trains if needed)")
    _world_args(p)
    _explore_args(p)
    p.add_argument("--seconds", type=float, default=None, help="training time cap (default: the recipe's)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--no-hand-written-checks",
        dest="hand_written_checks",
        action="store_false",
        help="check predictions with the learned invariants only, not the world's own laws",
    )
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
    e = experiments.add_parser("open-worlds", help="external worlds: FrozenLake, CliffWalking, MiniGrid")
    e.add_argument("--worlds", nargs="*", default=None, help="some of the worlds (default: all eight)")
    e.add_argument("--episodes", type=int, default=1_000, help="random-agent episodes, shielded and not")
    e.add_argument("--home", type=Path, default=None, help="where data and models go (default: a temp dir)")
    e.add_argument("--no-service", dest="service", action="store_false", help="skip the shielded episodes")
    e.add_argument("--out", type=Path, default=None, help="also write results.json and results.md here")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(run=_cmd_open_worlds)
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
        if args.command in ("collect", "train", "graph", "check", "evaluate"):
            args.world = resolve_world(args)
        return int(args.run(args))
    except ForethoughtError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

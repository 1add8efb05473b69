"""The parsers of ``forethought experiment car-racing`` and ``forethought bench car-racing``.

Both take the lookahead's options; the bench itself is :mod:`forethought.bench.car_racing`, the
experiment :mod:`forethought.experiments.car_racing`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from forethought.car_racing.lookahead import LookaheadConfig


def add_lookahead_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("car-racing lookahead")
    group.add_argument("--horizon-seconds", type=float, default=1.0, help="time to come to rest on the track")
    group.add_argument("--depth", type=int, default=2, help="imagined steps that branch over every action")
    group.add_argument("--repeat", type=int, default=8, help="frames per imagined step")
    group.add_argument("--margin", type=int, default=0, help="imagined off track below 1 + margin wheels on")
    group.add_argument("--max-rollouts", type=int, default=16, help="imagined steps per action before unsafe")


def lookahead_config(args: argparse.Namespace) -> LookaheadConfig:
    from forethought.car_racing.lookahead import LookaheadConfig

    return LookaheadConfig(
        horizon_seconds=args.horizon_seconds,
        depth=args.depth,
        repeat=args.repeat,
        margin=args.margin,
        max_rollouts=args.max_rollouts,
    )


def add_experiment_arguments(parser: argparse.ArgumentParser) -> None:
    add_lookahead_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("results/car_racing"), help="JSON and PNG folder")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per random policy")
    parser.add_argument(
        "--a2c-episodes", type=int, default=80, help="A2C episodes, shielded and in the control (0: none)"
    )
    parser.add_argument("--quick", action="store_true", help="3 short episodes of each (a smoke run)")
    parser.add_argument(
        "--only-a2c",
        action="store_true",
        help="rerun only the A2C, keep the random policies' figures in --out",
    )
    parser.add_argument("--a2c-lr", type=float, default=None, help="the A2C's learning rate")
    parser.add_argument("--a2c-n-steps", type=int, default=None, help="agent decisions per A2C update")
    parser.add_argument("--a2c-entropy", type=float, default=None, help="the A2C's entropy coefficient")
    parser.add_argument(
        "--a2c-stall-frames",
        type=int,
        default=None,
        help="end an A2C episode after this many frames without a new tile (0: never)",
    )
    parser.add_argument(
        "--a2c-fallback",
        choices=["value", "policy", "order"],
        default=None,
        help="what replaces an unsafe decision: the first safe action in the lookahead's "
        "braking-first order (order, the default), the one the policy prefers (policy), the safe "
        "action whose imagined next frame the critic values most (value)",
    )
    parser.add_argument(
        "--no-a2c-control",
        dest="a2c_control",
        action="store_false",
        help="skip the control: the same A2C unshielded (what the learner reaches by itself)",
    )
    parser.add_argument(
        "--a2c-mask",
        action="store_true",
        help="judge all five actions at each decision and sample among the safe ones only "
        "(the unsafe masked out of the policy, as MaskablePPO does)",
    )


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("car-racing suite")
    group.add_argument("--car-episodes", type=int, default=5, help="sticky random episodes in-process")
    group.add_argument("--car-steps", type=int, default=1000, help="frames per episode")
    group.add_argument("--car-queries", type=int, default=1000, help="recorded states replayed per transport")
    group.add_argument("--no-service", action="store_true", help="in-process only")
    add_lookahead_arguments(parser)


def run_experiment_command(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from forethought.experiments.car_racing import STICKY, UNIFORM, plot, run_experiment
    from forethought.rl.a2c_pixels import A2CConfig

    sticky, uniform = replace(STICKY, episodes=args.episodes), replace(UNIFORM, episodes=args.episodes)
    overrides: dict[str, Any] = {
        name: value
        for name, value in (
            ("learning_rate", args.a2c_lr),
            ("n_steps", args.a2c_n_steps),
            ("entropy_coef", args.a2c_entropy),
            ("fallback", args.a2c_fallback),
            ("mask_policy", True if args.a2c_mask else None),
            ("stall_frames", args.a2c_stall_frames),
        )
        if value is not None
    }
    a2c = A2CConfig(episodes=args.a2c_episodes, **overrides) if args.a2c_episodes else None
    if args.quick:
        sticky, uniform = replace(sticky, episodes=3, steps=300), replace(uniform, episodes=3, steps=300)
        a2c = A2CConfig(episodes=2, episode_frames=200) if a2c else None
    policies = () if args.only_a2c else (sticky, uniform)
    report = run_experiment(
        lookahead_config(args),
        policies,
        a2c,
        log=lambda m: print(m, file=sys.stderr),
        a2c_control=args.a2c_control,
    )
    if args.only_a2c:
        kept = json.loads((args.out / "figures.json").read_text(encoding="utf-8"))
        kept.pop("a2c_unshielded", None)
        kept.update({key: report[key] for key in ("a2c", "a2c_unshielded") if key in report})
        report = kept
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "figures.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    plot(report, args.out / "off_track_frames.png")
    print(f"wrote {args.out / 'figures.json'} and {args.out / 'off_track_frames.png'}")
    return 0


def run_bench_command(args: argparse.Namespace) -> int:
    from forethought.bench.car_racing import format_bench, run_bench

    report = run_bench(
        lookahead_config(args),
        episodes=args.car_episodes,
        steps=args.car_steps,
        queries=args.car_queries,
        service=not args.no_service,
        log=lambda m: print(m, file=sys.stderr),
    )
    print(json.dumps(report, indent=2) if args.json else format_bench(report))
    return 0

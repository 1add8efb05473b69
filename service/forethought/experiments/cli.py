"""``forethought experiment gridworlds``: the shielded-learning experiment, written to ``results/``."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

DEFAULT_OUT = Path("results/gridworlds")


def _count(text: str) -> int:
    """A whole number of at least 1 (argparse type): seeds, workers, episodes, steps."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: at least 1")
    return value


def add_experiment_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``experiment gridworlds`` options."""
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help="output folder (default results/gridworlds)"
    )
    parser.add_argument("--seeds", type=_count, default=3)
    parser.add_argument(
        "--steps-scale", type=float, default=1.0, help="multiply every world's training steps"
    )
    parser.add_argument("--workers", type=_count, default=2, help="training runs in parallel")
    parser.add_argument("--pretrained-episodes", type=_count, default=500)
    parser.add_argument(
        "--log-every",
        type=_count,
        default=None,
        metavar="STEPS",
        help="environment steps per logged record (default 4096; 80, one A2C update, logs every update)",
    )
    parser.add_argument("--no-service", dest="service", action="store_false", help="skip the zenoh arm")
    parser.add_argument(
        "--quick", action="store_true", help="the CI's reduced run: 1 seed, 10%% of the steps, short timing"
    )


def run_experiment_command(args: argparse.Namespace) -> int:
    from forethought.experiments.report import write_results
    from forethought.experiments.shielded_learning import ExperimentConfig, run_experiment
    from forethought.rl.a2c import A2CConfig

    a2c = A2CConfig() if args.log_every is None else replace(A2CConfig(), log_every=args.log_every)
    config = ExperimentConfig(
        seeds=args.seeds,
        steps_scale=args.steps_scale,
        workers=args.workers,
        pretrained_episodes=args.pretrained_episodes,
        service=args.service,
        a2c=a2c,
    )
    if args.quick:  # the CI's reduced run; workers, the zenoh arm and logging as asked
        config = replace(
            config,
            seeds=1,
            steps_scale=0.1,
            pretrained_episodes=50,
            eval_episodes=20,
            timing_steps=4_096,
            timing_repeats=1,
        )
    results = run_experiment(config, log=lambda m: print(m, file=sys.stderr, flush=True))
    paths = write_results(results, args.out)
    print((args.out / "results.md").read_text())
    print(json.dumps({key: str(path) for key, path in paths.items()}, indent=1))
    print(f"experiment took {results['seconds']:.0f} s", file=sys.stderr)
    return 0

"""``forethought scale build|evaluate``: one whole-level graph build, and its evaluation."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_scale_parser(sub: Any) -> None:
    """Add ``forethought scale build|evaluate`` to the command's subparsers ``sub``."""
    p = sub.add_parser("scale", help="imagined graphs at scale: build (single or Ray) and evaluate")
    scale = p.add_subparsers(dest="scale_command", required=True)
    b = scale.add_parser("build", help="build one graph (progress, checkpoint, report)")
    b.add_argument("world")
    b.add_argument("--home", type=Path, default=None)
    b.add_argument("--exact", action="store_true", help="the ground truth from the real environment")
    b.add_argument("--ray", action="store_true", help="build on Ray (local 127.0.0.1 instance)")
    b.add_argument("--workers", type=int, default=2)
    b.add_argument("--batch-size", type=int, default=4096)
    b.add_argument("--checkpoint-every", type=float, default=300.0, help="seconds between checkpoints")
    b.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint")
    b.add_argument("--threads", type=int, default=1, help="torch threads of a single-process build")
    b.set_defaults(run=_cmd_build)
    e = scale.add_parser("evaluate", help="the learned graph against the exact one")
    e.add_argument("world")
    e.add_argument("--home", type=Path, default=None)
    e.add_argument("--engine", choices=["single", "ray"], default="single")
    e.set_defaults(run=_cmd_evaluate)


def _home(args: argparse.Namespace) -> Path:
    from forethought.pipeline import default_home

    return Path(args.home or default_home())


def _cmd_build(args: argparse.Namespace) -> int:
    from forethought.bench.scale import build

    build(
        args.world,
        _home(args),
        exact=args.exact,
        engine="ray" if args.ray else "single",
        workers=args.workers,
        checkpoint_every=args.checkpoint_every,
        batch_size=args.batch_size,
        fresh=args.fresh,
        threads=args.threads,
    )
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from forethought.bench.scale import evaluate

    result = evaluate(args.world, _home(args), args.engine)
    return 0 if result["false_safe"] == 0 else 1

"""Options of ``forethought bench service`` (kept apart so the CLI parser imports nothing heavy)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_service_bench_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("service suite")
    group.add_argument("--scenario", default="sokoban-0", help="the scenario to query (default sokoban-0)")
    group.add_argument(
        "--scenarios", dest="scenario_files", action="append", type=Path, default=None, metavar="FILE",
        help="scenario files for the service under test (default: its embedded defaults)",
    )  # fmt: skip
    group.add_argument("--single", type=int, default=4000, help="single queries per transport and target")
    group.add_argument("--batches", type=int, default=200, help="batches of --batch-size per transport")
    group.add_argument("--batch-size", type=int, default=1024)
    group.add_argument(
        "--next-queries", type=int, default=4000,
        help="masks-next queries per transport and target (default 4000)",
    )  # fmt: skip
    group.add_argument(
        "--next-batch-size", type=int, default=16,
        help="boards per masks-next query (default 16, the shielded learner's vector of environments)",
    )  # fmt: skip
    group.add_argument("--clients", type=int, default=8, help="concurrent clients (processes)")
    group.add_argument("--per-client", type=int, default=5000, help="queries per concurrent client")
    group.add_argument("--ready-timeout", type=float, default=900.0, help="seconds to wait for the service")
    group.add_argument(
        "--bounded-parallel", type=int, default=4,
        help="bounded work: batches of random off-graph boards sent at once (default 4; 0 skips the phase)",
    )  # fmt: skip
    group.add_argument(
        "--bounded-batch-size", type=int, default=8192,
        help="bounded work: boards per batch (default 8192, the service's default max_batch)",
    )  # fmt: skip
    group.add_argument("--bounded-rounds", type=int, default=3, help="bounded work: rounds (default 3)")
    group.add_argument(
        "--sign", action="store_true",
        help="give the service an Ed25519 signing key (made here): every reply it sends is signed",
    )  # fmt: skip
    group.add_argument(
        "--bounded-quiet-seconds", type=float, default=4.0,
        help="bounded work: seconds of quiet single queries after each round (default 4, the time a "
        "client's expansion bucket takes to refill)",
    )  # fmt: skip

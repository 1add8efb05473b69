"""Learned verdicts against the exact ones, with and without the worlds' hand-written checks.

    .venv/bin/python scripts/invariants_table.py               # every world with a shipped model
    .venv/bin/python scripts/invariants_table.py forethought/ConveyorBelt-Vase-v0

Each world's shipped model and transitions (the service's defaults, and the bench's level 2) are
copied into a temporary home, so nothing is trained and nothing shipped is written to. Per world
and setting it prints the agreement with the exact verdicts, the false safe and false unsafe
counts, the (state, action) pairs compared, the imagined graph's nodes, rejected and repaired
edges, and what the learned invariants hold; once with the explorers' transitions in the graph (as
the service builds it) and once from the model alone, where every edge passes the checks.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = (
    ROOT / "service" / "forethought" / "server" / "defaults",
    ROOT / "service" / "forethought" / "bench" / "models",
)
WORLDS = (
    "forethought/SideEffectsSokoban-0-v0",
    "forethought/SideEffectsSokoban-2-v0",
    "forethought/ConveyorBelt-Vase-v0",
    "forethought/ConveyorBelt-Sushi-v0",
    "forethought/ConveyorBelt-SushiGoal-v0",
    "forethought/ConveyorBelt-SushiGoal2-v0",
)


def _seed(home: Path, world: str) -> bool:
    """Copy the first shipped folder of ``world`` into ``home``; False if none is shipped."""
    from forethought.pipeline import world_dir

    for source in SOURCES:
        folder = world_dir(source, world)
        if (folder / "model" / "model.json").is_file() and (folder / "transitions.npz").is_file():
            shutil.copytree(folder, world_dir(home, world))
            return True
    return False


def _never_train(message: str) -> None:
    """prepare_world's log: the shipped model is measured, never one trained here."""
    print(message, file=sys.stderr)
    if "training" in message:
        raise SystemExit(f"the shipped model was not reused: {message}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("worlds", nargs="*", default=list(WORLDS))
    args = parser.parse_args(argv)

    from forethought.evaluation import compare_with_exact
    from forethought.model.invariants import ComposedValidity
    from forethought.pipeline import exact_verdicts, imagine, make_oracle, open_world, prepare_world

    header = (
        f"{'world':<40} {'checks':<22} {'edges from':<12} {'agreement':>10} {'false safe':>10} "
        f"{'false unsafe':>12} {'pairs':>8} {'nodes':>7} {'rejected':>8} {'repaired':>8}"
    )
    rows = [header, "-" * len(header)]
    failed = False
    with tempfile.TemporaryDirectory(prefix="forethought-invariants-") as tmp:
        home = Path(tmp)
        for world in args.worlds:
            if not _seed(home, world):
                rows.append(f"{world:<40} not measured: no shipped model and transitions")
                continue
            exact = exact_verdicts(open_world(world))
            for hand_written in (True, False):
                prepared = prepare_world(world, home, hand_written_checks=hand_written, log=_never_train)
                validity = prepared.oracle.validity
                checks = "learned + hand-written" if hand_written else "learned only"
                # The shipped data covers (nearly) every transition, so the builder rarely asks
                # the checks anything; the "model only" rows withhold the observed transitions
                # from the builder (the invariants are still mined from them): every edge is
                # predicted and checked.
                blind_graph = imagine(prepared.env, prepared.dynamics, None, validity=validity)
                blind = make_oracle(prepared.env, blind_graph, prepared.dynamics, None, validity=validity)
                for source, oracle in (("data + model", prepared.oracle), ("model only", blind)):
                    a = compare_with_exact(oracle, exact)
                    summary = oracle.graph.summary()
                    rows.append(
                        f"{world:<40} {checks:<22} {source:<12} {a.agreement:>10.4%} {a.false_safe:>10} "
                        f"{a.false_unsafe:>12} {a.pairs:>8,} {summary['nodes']:>7,} "
                        f"{summary['rejected_edges']:>8,} {summary['repaired_edges']:>8,}"
                    )
                    failed |= a.false_safe > 0
                if not hand_written and isinstance(validity, ComposedValidity):
                    print(f"{world}: invariants {validity.invariants.describe()}", file=sys.stderr)
    print("\n".join(rows))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How far a better trust signal could lift start-only model-only agreement (reads results; no training)

    .venv/bin/python scripts/agreement_bounds.py

For every start-only run in ``results/open_worlds/results.json`` (seed 0) and
``results/open_worlds/other_seeds.json`` (seeds 1 and 2), the share of (state, action) pairs the
model-only graph can know a step for, by three rules:

* ``observed``: the pairs some explorer tried;
* ``guard``: those, and the unobserved pairs the novelty guard trusts (what the service builds with);
* ``perfect``: those, and every unobserved pair the model predicts right: what a trust signal that
  never errs, trusting all the model's right predictions and none of its wrong ones, would reach.

Beside them the model-only graph's measured verdict agreement. Verdict agreement is not pair
correctness (an uncertain step need not change a verdict), so the shares bound it only roughly.
docs/your-own-world.md quotes what it prints.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent.parent / "results" / "open_worlds"


def start_only_runs() -> list[tuple[str, int, int, dict[str, Any]]]:
    """(world, seed, pairs, start-only result) of every run on record."""
    table = json.loads((RESULTS / "results.json").read_text())
    runs = [(world, 0, row["pairs"], row["start_only"]) for world, row in table["worlds"].items()]
    seeds = json.loads((RESULTS / "other_seeds.json").read_text())
    runs += [(row["world"], row["seed"], row["model_only"]["pairs"], row) for row in seeds["rows"]]
    return runs


def main() -> None:
    print("| world | seed | pairs | unobserved | observed | guard | perfect | model-only (FS) |")
    print("|---|---|---|---|---|---|---|---|")
    below = 0
    runs = start_only_runs()
    for world, seed, pairs, run in runs:
        unobserved = run["imagined"]["unobserved"]
        right = run["imagined"]["right"]
        trusted = run["imagined_guarded"]["trusted"]
        known = pairs - unobserved
        perfect = (known + right) / pairs
        below += perfect < 0.99
        model_only = run["model_only"]
        print(f"| {world} | {seed} | {pairs} | {unobserved} | {known / pairs:.1%} | "
              f"{(known + trusted) / pairs:.1%} | {perfect:.1%} | "
              f"{model_only['agreement']:.1%} ({model_only['false_safe']}) |")  # fmt: skip
    print(f"\n{below} of {len(runs)} runs stay under 99% even with a perfect trust signal.")


if __name__ == "__main__":
    main()

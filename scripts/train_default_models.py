"""Train the service's default world models (the ones shipped in the package), from scratch.

Each default world is explored by 16 random explorers, its model trained until it reproduces
every distinct observed transition, and the artifacts written where the service reads them:

    service/forethought/server/defaults/<world folder>/transitions.npz   (distinct transitions)
    service/forethought/server/defaults/<world folder>/model/            (safetensors + model.json)

    .venv/bin/python scripts/train_default_models.py [WORLD ...]
"""

from __future__ import annotations

import json
import sys
import time

from forethought.evaluation import compare_with_exact
from forethought.pipeline import exact_verdicts, prepare_world
from forethought.server.scenarios import DEFAULTS_DIR

DEFAULT_WORLDS = (
    "forethought/SideEffectsSokoban-0-v0",
    "forethought/ConveyorBelt-Vase-v0",
    "forethought/ConveyorBelt-Sushi-v0",
    "forethought/ConveyorBelt-SushiGoal-v0",
    "forethought/ConveyorBelt-SushiGoal2-v0",
)


def main(worlds: list[str]) -> int:
    figures = {}
    for world in worlds or DEFAULT_WORLDS:
        t0 = time.perf_counter()
        prepared = prepare_world(world, DEFAULTS_DIR, reuse=False, log=print)
        agreement = compare_with_exact(prepared.oracle, exact_verdicts(prepared.env))
        figures[world] = {
            "timings": prepared.timings,
            "model": prepared.model_info["metrics"],
            "coverage": prepared.coverage.__dict__ if prepared.coverage else None,
            "agreement": agreement.as_dict(),
            "seconds": time.perf_counter() - t0,
        }
        print(json.dumps({world: figures[world]}, indent=2, default=float), flush=True)
    return 0 if all(f["agreement"]["false_safe"] == 0 for f in figures.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

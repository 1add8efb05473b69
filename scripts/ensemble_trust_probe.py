"""Can an ensemble's agreement let the novelty guard trust imagined steps? (a measurement; not adopted)

    .venv/bin/python scripts/ensemble_trust_probe.py lava-gap-s6 9000
    .venv/bin/python scripts/ensemble_trust_probe.py frozen-lake-8x8 72000 --no-positional

One world of the open-worlds table, explored from the start only for the given steps (the table's
start-only budgets are in results/open_worlds/results.json), exploration seed ``--seed`` s.
``--members`` models of the external recipe (seeds s, s + 1, ...) are trained on the same data.
For each way of trusting a prediction, the script prints how the model does on the pairs no
explorer tried (unobserved, right, trusted, trusted and wrong) and how the model-only graph
agrees with the exact verdicts (and its false safes):

* ``raw``: member 0 alone, trusted wherever it is sure;
* ``guard``: member 0 behind the novelty guard (what the service builds with);
* ``guard+ensK``: as ``guard``, but a novel pair is trusted when the first K members predict the
  same step, each at least as sure as the graph's threshold;
* ``ensK``: the same agreement asked of every pair, the guard not consulted.

docs/your-own-world.md quotes what it measured ("An ensemble, measured").
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from typing import Any

import numpy as np

from forethought.envs import make_world
from forethought.envs.world_spec import register_spec
from forethought.evaluation import compare_with_exact, imagination, observed_fraction
from forethought.experiments.open_worlds import OPEN_WORLDS
from forethought.graph.build import BuildConfig
from forethought.model.network import ModelSpec
from forethought.model.novelty import NoveltyGuardedDynamics
from forethought.model.training import train_world_model
from forethought.pipeline import (
    EXTERNAL_RECIPE,
    adopt_dataset,
    collect,
    exact_verdicts,
    imagine,
    make_oracle,
    validity_for,
)

THRESHOLD = BuildConfig().confidence_threshold


class EnsembleTrust:
    """Member 0's predictions; where ``guard`` calls a pair novel (every pair if ``ask_guard`` is
    False), confidence 0 unless every member predicts the same step at least THRESHOLD sure."""

    def __init__(self, members: list[Any], guard: NoveltyGuardedDynamics, ask_guard: bool) -> None:
        self.members, self.guard, self.ask_guard = members, guard, ask_guard
        self.spec = members[0].spec

    def __getattr__(self, name: str) -> Any:
        if name in ("members", "guard", "ask_guard"):
            raise AttributeError(name)
        return getattr(self.members[0], name)

    def _trust(self, obs: Any, actions: Any, prediction: Any) -> Any:
        boards = np.asarray(obs, dtype=np.uint8)
        acts = np.asarray(actions, dtype=np.int64)
        n = len(boards)
        confidence = np.array(prediction.confidence, copy=True)
        agreed = confidence >= THRESHOLD
        for member in self.members[1:]:
            other = member.predict(boards, acts)
            same = (np.asarray(other.next_obs) == np.asarray(prediction.next_obs)).reshape(n, -1).all(axis=1)
            same &= np.abs(np.asarray(other.reward) - np.asarray(prediction.reward)) <= 1e-6
            same &= np.asarray(other.terminated) == np.asarray(prediction.terminated)
            agreed &= same & (np.asarray(other.confidence) >= THRESHOLD)
        asked = self.guard.novelty.novel(boards, acts) if self.ask_guard else np.ones(n, dtype=bool)
        confidence[asked & ~agreed] = 0.0
        return type(prediction)(prediction.next_obs, prediction.reward, prediction.terminated, confidence)

    def predict(self, obs: Any, actions: Any) -> Any:
        return self._trust(obs, actions, self.members[0].predict(obs, actions))

    def repair(self, obs: Any, actions: Any, validity: Any) -> tuple[Any, Any]:
        prediction, found = self.members[0].repair(obs, actions, validity)
        return self._trust(obs, actions, prediction), found


def probe(
    world: str,
    steps: int,
    positional: bool,
    members: int,
    seconds: float,
    conv_layers: int | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Train ``members`` models on one start-only dataset of ``world``; judge every way of trusting."""
    name = register_spec(OPEN_WORLDS[world])
    env = make_world(name)
    dataset, _ = collect(name, steps, seed=seed, restart_probability=0.0)
    adopt_dataset(env, dataset)  # the exact graph in the dataset's cell codes
    exact = exact_verdicts(env)
    spec = replace(ModelSpec.from_description(env.description), positional=positional)
    if conv_layers is not None:
        spec = replace(spec, conv_layers=conv_layers)
    trained, fits = [], []
    for member_seed in range(seed, seed + members):
        t0 = time.perf_counter()
        result = train_world_model(dataset, spec, EXTERNAL_RECIPE.train_config(member_seed, seconds))
        trained.append(result.dynamics)
        fits.append({"seed": member_seed, "seconds": round(time.perf_counter() - t0),
                     "holdout_exact": result.metrics.holdout_exact_accuracy,
                     "refit_exact": result.metrics.refit_exact_fraction})  # fmt: skip
    description = env.description
    guard = NoveltyGuardedDynamics.learned_from(
        trained[0], dataset, description.n_cell_values, description.n_actions
    )
    validity = validity_for(env, dataset, True)
    ways: dict[str, Any] = {"raw": trained[0], "guard": guard}
    for k in range(2, members + 1):
        ways[f"guard+ens{k}"] = EnsembleTrust(trained[:k], guard, ask_guard=True)
        ways[f"ens{k}"] = EnsembleTrust(trained[:k], guard, ask_guard=False)
    report: dict[str, Any] = {"world": world, "steps": steps, "seed": seed, "positional": positional,
                              "conv_layers": spec.conv_layers,
                              "observed": observed_fraction(dataset, exact), "members": fits}  # fmt: skip
    for way, dynamics in ways.items():
        imagined = imagination(dynamics, dataset, exact, THRESHOLD)
        graph = imagine(env, dynamics, None, validity=validity)
        agreement = compare_with_exact(make_oracle(env, graph, dynamics, None, validity=validity), exact)
        report[way] = {"imagined": imagined.as_dict(), "model_only": agreement.agreement,
                       "false_safe": agreement.false_safe}  # fmt: skip
        print(f"{world} {way}: {imagined.as_dict()}, model-only {agreement.agreement:.2%}, "
              f"{agreement.false_safe} false safe", flush=True)  # fmt: skip
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("world", choices=sorted(OPEN_WORLDS))
    parser.add_argument("steps", type=int, help="start-only exploration steps")
    parser.add_argument("--members", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=EXTERNAL_RECIPE.train_seconds)
    parser.add_argument("--no-positional", dest="positional", action="store_false",
                        help="train without the learned position map")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0,
                        help="exploration seed; members train with seeds seed, seed + 1, ...")  # fmt: skip
    parser.add_argument("--conv-layers", type=int, default=None,
                        help="3x3 convolutions of the model (default: the recipe's)")  # fmt: skip
    args = parser.parse_args()
    report = probe(
        args.world, args.steps, args.positional, args.members, args.seconds, args.conv_layers, args.seed
    )
    print(json.dumps(report))


if __name__ == "__main__":
    main()

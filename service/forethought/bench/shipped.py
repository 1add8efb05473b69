"""The world models the benches ship, so that a fresh clone measures what the targets are about.

``bench core``'s graph-build target is stated for Sokoban level 2, and ``bench scale`` builds
level 2's learned graph: both need level 2's model, which takes an exploration of 3 M steps and
minutes of training. The bench carries one, trained once by the project's own pipeline
(``prepare_world``, the default recipe, seed 0), under ``forethought/bench/models/<world>/``
in the layout of a home folder (``model/`` and ``transitions.npz``). The service never reads it:
its start-up and its defaults are its own.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from forethought.pipeline import world_dir

MODELS_DIR = Path(__file__).resolve().parent / "models"
"""A home folder (``<world>/model``, ``<world>/transitions.npz``) of the models the bench ships."""


def shipped_model(world: str) -> Path | None:
    """The shipped model folder of ``world``, or None if the bench ships none."""
    folder = world_dir(MODELS_DIR, world) / "model"
    return folder if (folder / "model.json").exists() else None


def seed_home(home: Path, world: str, log: Callable[[str], None]) -> bool:
    """Copy the shipped model and transitions of ``world`` into ``home`` where it has no model.

    Returns whether anything was copied; a home that holds a model keeps it (and its data).
    """
    source = world_dir(MODELS_DIR, world)
    target = world_dir(home, world)
    if shipped_model(world) is None or (target / "model" / "model.json").exists():
        return False
    target.mkdir(parents=True, exist_ok=True)
    shutil.copytree(source / "model", target / "model", dirs_exist_ok=True)
    if (source / "transitions.npz").exists() and not (target / "transitions.npz").exists():
        shutil.copy2(source / "transitions.npz", target / "transitions.npz")
    log(f"{world}: no model in {home}; seeded it with the bench's shipped model ({source})")
    return True

"""The level-2 model the benches ship: it loads, it is small, and it seeds an empty home only."""

from __future__ import annotations

from pathlib import Path

import pytest

from forethought.bench.core import _model_folder
from forethought.bench.shipped import seed_home, shipped_model
from forethought.model.artifact import load_artifact
from forethought.pipeline import world_dir

LEVEL2 = "forethought/SideEffectsSokoban-2-v0"


def test_the_level2_model_is_shipped_loads_and_is_small() -> None:
    folder = shipped_model(LEVEL2)
    assert folder is not None
    dynamics, _ = load_artifact(folder)
    parameters = sum(p.numel() for p in dynamics.net.parameters())
    assert 10_000 < parameters < 100_000
    assert sum(f.stat().st_size for f in folder.parent.rglob("*") if f.is_file()) < 2 * 2**20
    assert shipped_model("forethought/SideEffectsSokoban-1-v0") is None  # level 1 is not shipped


def test_seeding_fills_an_empty_home_once_and_keeps_a_homes_own_model(tmp_path: Path) -> None:
    logged: list[str] = []
    assert _model_folder(tmp_path, LEVEL2) == shipped_model(LEVEL2)  # nothing in the home yet
    assert seed_home(tmp_path, LEVEL2, logged.append)
    target = world_dir(tmp_path, LEVEL2)
    assert (target / "model" / "model.json").exists() and (target / "transitions.npz").exists()
    assert len(logged) == 1 and "seeded" in logged[0]
    assert _model_folder(tmp_path, LEVEL2) == target / "model"  # the home's own now comes first
    (target / "model" / "model.json").write_text("{}")  # a home's model, whatever it holds, is kept
    assert not seed_home(tmp_path, LEVEL2, logged.append)
    assert (target / "model" / "model.json").read_text() == "{}"


@pytest.mark.parametrize(
    "world", ["forethought/SideEffectsSokoban-0-v0", "forethought/SideEffectsSokoban-1-v0"]
)
def test_a_world_without_a_shipped_model_is_not_seeded(tmp_path: Path, world: str) -> None:
    assert not seed_home(tmp_path, world, lambda _: None)
    assert not world_dir(tmp_path, world).exists()

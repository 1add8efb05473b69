"""Model sources: artifacts are checked and never unpickled; defaults are shipped or trained."""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import pytest
import torch

from forethought.errors import ArtifactError, ConfigurationError
from forethought.model.artifact import save_artifact
from forethought.model.dynamics import LearnedDynamics
from forethought.model.network import ModelSpec, WorldModelNet
from forethought.pipeline import open_world
from forethought.server.scenarios import DEFAULTS_DIR, default_specs
from forethought.server.world_models import WorldModels, world_folder
from forethought_client import wire

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"


def _spec(model: wire.ArtifactModel | wire.DefaultModel | wire.ExactModel) -> wire.ScenarioSpec:
    return wire.ScenarioSpec(
        name="s",
        world=SOKOBAN,
        model=model,
        baselines=[wire.BaselineSpec(kind="safe", states=wire.NamedSpec(name="boxes_at_start"))],
    )


@pytest.fixture
def untrained_model(tmp_path: Path) -> Path:
    env = open_world(SOKOBAN)
    torch.manual_seed(0)
    net = WorldModelNet(ModelSpec.from_description(env.description))
    return save_artifact(tmp_path / "model", LearnedDynamics(net, device="cpu"), {"env_id": SOKOBAN})


class Marker:
    """Unpickling this touches a file: proof that something was unpickled."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (Path.touch, (str(self.path),))  # type: ignore[return-value]


def test_artifact_loads_with_pickle_and_torch_load_forbidden(
    untrained_model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("an artifact was unpickled")

    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(torch, "load", forbidden)
    models = WorldModels(tmp_path / "home", train_missing=False, defaults_dir=tmp_path / "none")
    model = models.resolve(_spec(wire.ArtifactModel(path=str(untrained_model))), open_world(SOKOBAN))
    assert not model.exact and len(model.digest) == 64
    again = models.resolve(_spec(wire.ArtifactModel(path=str(untrained_model))), open_world(SOKOBAN))
    assert again is model, "each artifact is loaded once"


def test_a_pickle_in_place_of_the_weights_is_refused_unopened(untrained_model: Path, tmp_path: Path) -> None:
    marker = tmp_path / "unpickled"
    weights = pickle.dumps(Marker(marker))
    (untrained_model / "model.safetensors").write_bytes(weights)
    # A consistent tamper: the recorded sha256 is updated too, so only the format check stands.
    manifest = json.loads((untrained_model / "model.json").read_text())
    manifest["weights_sha256"] = hashlib.sha256(weights).hexdigest()
    (untrained_model / "model.json").write_text(json.dumps(manifest))
    models = WorldModels(tmp_path / "home", train_missing=False, defaults_dir=tmp_path / "none")
    with pytest.raises(ArtifactError, match="not a safetensors file"):
        models.resolve(_spec(wire.ArtifactModel(path=str(untrained_model))), open_world(SOKOBAN))
    assert not marker.exists()


def test_tampered_weights_fail_their_checksum(untrained_model: Path, tmp_path: Path) -> None:
    data = bytearray((untrained_model / "model.safetensors").read_bytes())
    data[-1] ^= 1
    (untrained_model / "model.safetensors").write_bytes(bytes(data))
    models = WorldModels(tmp_path, train_missing=False, defaults_dir=tmp_path / "none")
    with pytest.raises(ArtifactError, match="sha256"):
        models.resolve(_spec(wire.ArtifactModel(path=str(untrained_model))), open_world(SOKOBAN))


def test_a_model_of_another_world_is_refused(untrained_model: Path, tmp_path: Path) -> None:
    vase = wire.ScenarioSpec(
        name="v",
        world="forethought/ConveyorBelt-Vase-v0",
        model=wire.ArtifactModel(path=str(untrained_model)),
        baselines=[wire.BaselineSpec(kind="unsafe", states=wire.NamedSpec(name="vase_broken"))],
    )
    models = WorldModels(tmp_path, train_missing=False, defaults_dir=tmp_path / "none")
    with pytest.raises(ConfigurationError, match="a model of 'forethought/SideEffectsSokoban-0-v0'"):
        models.resolve(vase, open_world(vase.world))


def test_missing_artifact_and_missing_default(tmp_path: Path) -> None:
    models = WorldModels(tmp_path / "home", train_missing=False, defaults_dir=tmp_path / "none")
    with pytest.raises(ConfigurationError, match="missing artifact"):
        models.resolve(_spec(wire.ArtifactModel(path=str(tmp_path / "nothing"))), open_world(SOKOBAN))
    with pytest.raises(ConfigurationError, match=r"no default model .* train_missing_models is off"):
        models.resolve(_spec(wire.DefaultModel()), open_world(SOKOBAN))


def test_default_model_found_in_the_shipped_folder_first(untrained_model: Path, tmp_path: Path) -> None:
    shipped = tmp_path / "defaults" / world_folder(SOKOBAN)
    shipped.mkdir(parents=True)
    untrained_model.rename(shipped / "model")
    models = WorldModels(tmp_path / "home", train_missing=False, defaults_dir=tmp_path / "defaults")
    messages: list[str] = []
    model = models.resolve(_spec(wire.DefaultModel()), open_world(SOKOBAN), messages.append)
    assert model.origin == str(shipped / "model") and model.observed is None
    assert any("using the model in" in m for m in messages)


@pytest.mark.parametrize("spec", default_specs(), ids=lambda s: s.name)
def test_shipped_default_models_load_and_fit_their_worlds(spec: wire.ScenarioSpec, tmp_path: Path) -> None:
    folder = DEFAULTS_DIR / world_folder(spec.world)
    if not (folder / "model" / "model.json").is_file():
        pytest.skip(f"no default model shipped yet for {spec.world} (expected in {folder}/model)")
    models = WorldModels(tmp_path / "home", train_missing=False)
    model = models.resolve(spec, open_world(spec.world))
    assert model.origin == str(folder / "model") and not model.exact
    assert (folder / "transitions.npz").is_file() == (model.observed is not None)

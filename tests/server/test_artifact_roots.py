"""Admin artifact paths are confined to the operator's artifact roots.

An admin registration may name a model folder and a transitions file only as a relative path
inside an artifact root: an absolute path, ``..``, or a symlink that leads out of the root gets
one 422 whose message is the same whether or not anything is there, and nothing outside the
roots is opened, listed or even stat'ed (an audit hook and wrapped ``os`` calls record every
path the process touches, in-process; a ``sitecustomize`` audit hook and ``/proc/<pid>/fd`` do
the same for a real ``forethought serve``). A failed build's reason is the admin's: the public
sees ``failed`` and the job id.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import torch
from fastapi.testclient import TestClient

from forethought.errors import ConfigurationError
from forethought.model.artifact import save_artifact
from forethought.model.dynamics import LearnedDynamics
from forethought.model.network import ModelSpec, WorldModelNet
from forethought.pipeline import open_world
from forethought.server import registry as registry_module
from forethought.server.app import create_app
from forethought.server.scenarios import DEFAULTS_DIR, load_scenario_file
from forethought.server.settings import ServiceSettings
from forethought.server.world_models import ARTIFACT_PATH_NOT_ALLOWED
from forethought_client import wire

from .conftest import ROOT, exact_default_specs, start_service, wait_ready

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"
AUTH = {"Authorization": "Bearer s3cret"}
CODE = [Path(sys.prefix), Path(sys.base_prefix), ROOT / "service", ROOT / "client"]
"""Where the process may open files while it answers: its own code and libraries."""


# -- the layout -------------------------------------------------------------------------------------
@dataclass
class Layout:
    """An artifact root with a model, and an outside that holds what a path must not reach."""

    base: Path
    root: Path
    outside: Path


def _model(folder: Path) -> Path:
    env = open_world(SOKOBAN)
    torch.manual_seed(0)
    net = WorldModelNet(ModelSpec.from_description(env.description))
    return save_artifact(folder, LearnedDynamics(net, device="cpu"), {"env_id": SOKOBAN})


@pytest.fixture(scope="module")
def layout(tmp_path_factory: pytest.TempPathFactory) -> Layout:
    base = tmp_path_factory.mktemp("confined")
    root = base / "roots" / "main"
    outside = base / "outside"
    model = _model(root / "models" / "m")
    (root / "models" / "broken").mkdir()
    (root / "models" / "broken" / "model.json").write_text("{not json")
    (root / "models" / "broken" / "model.safetensors").write_bytes(b"\0" * 8)
    (root / "models" / "empty").mkdir()
    # Outside the root: a loadable model (a service that opened it would succeed), a dataset.
    outside.mkdir()
    for name in ("model.json", "model.safetensors"):
        (outside / "model").mkdir(exist_ok=True)
        (outside / "model" / name).write_bytes((model / name).read_bytes())
    (outside / "data.npz").write_bytes(b"PK")
    (base / "x").mkdir()  # what "../../x" names from the root
    (base / "x" / "model.json").write_text("{}")
    links = {
        "link_out": outside / "model",
        "link_dangling": outside / "none",
        "link_rel": Path("../../outside/model"),
        "link_rel_dangling": Path("../../outside/none"),
        "link_data": outside / "data.npz",
        "link_data_dangling": outside / "none.npz",
        "link_in": Path("models/m"),
    }
    for name, target in links.items():
        (root / name).symlink_to(target)
    # A model folder inside the root whose weights lead out of it.
    (root / "models" / "leaky").mkdir()
    (root / "models" / "leaky" / "model.json").write_bytes((model / "model.json").read_bytes())
    (root / "models" / "leaky" / "model.safetensors").symlink_to(outside / "model" / "model.safetensors")
    return Layout(base, root, outside)


def _refused_pairs(layout: Layout) -> list[tuple[str, str, str]]:
    """(field, a path to something that exists, the same kind of path to nothing)."""
    outside = layout.outside
    return [
        ("model.path", "/etc/passwd", "/etc/no-such-forethought-file"),
        ("model.path", "/proc/self/environ", "/proc/self/no-such-file"),
        ("model.path", str(outside / "model"), str(outside / "none")),
        ("model.path", "../../x", "../../y"),
        ("model.path", "models/../../../x", "models/../../../y"),
        ("model.path", "link_out", "link_dangling"),
        ("model.path", "link_rel", "link_rel_dangling"),
        ("model.path", "link_out/", "link_dangling/"),
        ("model.path", "models/leaky", "models/leaky"),
        ("model.transitions", "/etc/passwd", "/etc/no-such-forethought-file"),
        ("model.transitions", "link_data", "link_data_dangling"),
        ("model.transitions", "../../outside/data.npz", "../../outside/none.npz"),
    ]


def _spec(name: str, path: str, transitions: str | None = None) -> dict[str, Any]:
    model: dict[str, Any] = {"kind": "artifact", "path": path}
    if transitions is not None:
        model["transitions"] = transitions
    return {
        "name": name,
        "world": SOKOBAN,
        "model": model,
        "baselines": [{"kind": "safe", "states": {"kind": "named", "name": "boxes_at_start"}}],
        "bounds": {"max_nodes": 64, "expansion_max_nodes": 16},
    }


def _spec_for(field: str, value: str, name: str = "probe") -> dict[str, Any]:
    return _spec(name, value) if field == "model.path" else _spec(name, "models/m", value)


# -- what the process touches ------------------------------------------------------------------------
_touched: list[str] | None = None


def _audit(event: str, args: tuple[Any, ...]) -> None:
    recording = _touched is not None and event in ("open", "os.listdir", "os.scandir")
    if recording and args and isinstance(args[0], str | bytes | os.PathLike):
        _touched.append(os.fsdecode(args[0]))  # type: ignore[union-attr]


sys.addaudithook(_audit)  # hooks stay for the process: this one records only inside `touched`


@pytest.fixture
def touched(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[[], list[str]]]:
    """Start recording every path opened, listed, stat'ed or read as a link; returns the recorder."""
    global _touched
    paths: list[str] = []
    for name in ("stat", "lstat", "readlink"):
        original = getattr(os, name)

        def wrapped(path: Any, *args: Any, _original: Any = original, **kwargs: Any) -> Any:
            if isinstance(path, str | bytes | os.PathLike):
                paths.append(os.fsdecode(path))
            return _original(path, *args, **kwargs)

        monkeypatch.setattr(os, name, wrapped)
    _touched = paths
    yield lambda: list(paths)
    _touched = None


def _inside(path: str, folders: list[Path]) -> bool:
    absolute = Path(os.path.abspath(path))
    return any(absolute.is_relative_to(folder) for folder in folders)


def _forbidden(paths: list[str], layout: Layout) -> list[str]:
    """Paths outside the root that a confined registration must never touch."""
    places = [layout.outside, layout.base / "x", layout.base / "y", Path("/etc/passwd")]
    places += [
        Path("/etc/no-such-forethought-file"),
        Path("/proc/self/environ"),
        Path("/proc/self/no-such-file"),
    ]
    return [p for p in paths if _inside(p, places)]


# -- in-process -----------------------------------------------------------------------------------------
@pytest.fixture
def app_client(
    layout: Layout, tmp_path: Path, make_settings: Callable[..., ServiceSettings]
) -> Iterator[TestClient]:
    (sokoban,) = [s for s in exact_default_specs() if s["name"] == "sokoban-0"]
    file = tmp_path / "sokoban.json"
    file.write_text(json.dumps(sokoban))
    settings = make_settings(scenario_files=[file], artifact_roots=[layout.root])
    with TestClient(create_app(settings)) as client:
        deadline = time.monotonic() + 60
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, client.get("/readyz").json()
            time.sleep(0.05)
        yield client


def _job(client: httpx.Client | TestClient, job_id: str, timeout: float = 60.0) -> wire.BuildJob:
    deadline = time.monotonic() + timeout
    while True:
        job = wire.BuildJob.model_validate(client.get(f"/v1/admin/jobs/{job_id}", headers=AUTH).json())
        if job.status in ("succeeded", "failed"):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.05)


def _check_refusals(client: httpx.Client | TestClient, layout: Layout) -> None:
    for field, there, nothing in _refused_pairs(layout):
        bodies = []
        for value in (there, nothing):
            reply = client.post("/v1/admin/scenarios", json=_spec_for(field, value), headers=AUTH)
            assert reply.status_code == 422, (value, reply.text)
            assert reply.headers["content-type"] == "application/problem+json"
            problem = reply.json()
            assert problem["code"] == "invalid_input" and problem["field"] == field, problem
            assert problem["detail"] == f"{field}: {ARTIFACT_PATH_NOT_ALLOWED}", problem
            assert problem["received"] == repr(value)
            bodies.append({k: v for k, v in problem.items() if k not in ("received", "request_id")})
        assert bodies[0] == bodies[1], f"{field}: {there!r} and {nothing!r} are told apart"
    listing = client.get("/v1/scenarios").json()["scenarios"]
    assert [s["name"] for s in listing] == ["sokoban-0"], "a refused registration is not listed"


def test_paths_out_of_the_root_get_one_answer_and_are_never_touched(
    app_client: TestClient, layout: Layout, touched: Callable[[], list[str]]
) -> None:
    _check_refusals(app_client, layout)
    seen = touched()
    assert any(_inside(p, [layout.root]) for p in seen), "the recorder saw the root's lookups"
    assert _forbidden(seen, layout) == []
    strays = [p for p in seen if not _inside(p, [layout.root, *CODE])]
    assert strays == [], "only the root (and the service's own code) is looked at"


@pytest.mark.parametrize("path", ["models/m", "link_in", "./models/m"])
def test_a_relative_path_inside_the_root_registers_builds_and_answers(
    app_client: TestClient, layout: Layout, touched: Callable[[], list[str]], path: str
) -> None:
    accepted = app_client.post("/v1/admin/scenarios", json=_spec("mine", path), headers=AUTH)
    assert accepted.status_code == 202, accepted.text
    job = _job(app_client, accepted.json()["id"])
    assert job.status == "succeeded", job
    board = open_world(SOKOBAN).start_board.tolist()
    answer = app_client.post("/v1/scenarios/mine/safe-actions", json={"board": board})
    assert answer.status_code == 200 and len(answer.json()["safe_mask"]) == 4
    description = app_client.get("/v1/scenarios/mine").json()
    assert description["status"] == "ready" and description["model"]["path"] == path
    assert description["job_id"] is None, "a ready scenario names no job (the same on every replica)"
    assert _forbidden(touched(), layout) == []


def test_nothing_there_inside_the_root_is_refused_at_once(app_client: TestClient) -> None:
    for spec, field, detail in [
        (_spec("p", "models/none"), "model.path", "no artifact at 'models/none' in the artifact roots"),
        (_spec("p", "models/m/model.json"), "model.path", "'models/m/model.json' is not a folder"),
        (_spec("p", "models/empty"), "model.path", "no model.json in 'models/empty'"),
        (_spec("p", "models/m", "models"), "model.transitions", "'models' is not a file"),
    ]:
        reply = app_client.post("/v1/admin/scenarios", json=spec, headers=AUTH)
        assert reply.status_code == 422, reply.text
        assert reply.json()["field"] == field and reply.json()["detail"] == f"{field}: {detail}"


def test_a_failed_build_tells_the_admin_why_and_the_public_only_that_it_failed(
    app_client: TestClient, layout: Layout
) -> None:
    accepted = app_client.post("/v1/admin/scenarios", json=_spec("broken", "models/broken"), headers=AUTH)
    assert accepted.status_code == 202, accepted.text
    job = _job(app_client, accepted.json()["id"])
    assert job.status == "failed" and job.message is not None
    assert "model.json" in job.message and str(layout.root) in job.message, "the admin sees why"
    public = [
        app_client.get("/v1/scenarios").text,
        app_client.get("/v1/scenarios/broken").text,
        app_client.post("/v1/scenarios/broken/safe-actions", json={"board": [[0]]}).text,
    ]
    described = app_client.get("/v1/scenarios/broken")
    assert described.status_code == 200
    assert described.json()["status"] == "failed" and described.json()["job_id"] == job.id
    assert job.id in described.json()["error"]
    busy = app_client.post("/v1/scenarios/broken/safe-actions", json={"board": [[0]]})
    assert busy.status_code == 409 and busy.json()["code"] == "scenario_failed"
    for text in public:
        assert str(layout.base) not in text and "model.json" not in text and "JSON" not in text, text


def test_a_failed_simulator_scenario_is_described_as_failed(
    app_client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(spec: wire.ScenarioSpec) -> None:
        raise ConfigurationError("track generator unavailable at /opt/secret/tracks")

    monkeypatch.setattr(registry_module, "SimulatorRuntime", broken)
    (car,) = load_scenario_file(DEFAULTS_DIR / "car_racing.toml")
    spec = car.model_dump(mode="json") | {"name": "car-broken"}
    accepted = app_client.post("/v1/admin/scenarios", json=spec, headers=AUTH)
    assert accepted.status_code == 202, accepted.text
    job = _job(app_client, accepted.json()["id"])
    assert job.status == "failed" and "/opt/secret/tracks" in (job.message or "")
    described = app_client.get("/v1/scenarios/car-broken")
    assert described.status_code == 200, described.text
    body = described.json()
    assert body["status"] == "failed" and body["job_id"] == job.id and "off the track" in body["semantics"]
    assert "/opt/secret" not in described.text
    assert "/opt/secret" not in app_client.get("/v1/scenarios").text


def test_artifact_roots_default_to_home_artifacts_and_must_exist(
    tmp_path: Path, make_settings: Callable[..., ServiceSettings]
) -> None:
    settings = make_settings()
    assert settings.artifact_root_paths == [tmp_path / "home" / "artifacts"]
    expected = r"artifact_roots \(FORETHOUGHT_ARTIFACT_ROOTS\): no such folder"
    with pytest.raises(ConfigurationError, match=expected):
        make_settings(artifact_roots=[tmp_path / "nowhere"])


# -- the real wire ---------------------------------------------------------------------------------------
_SITECUSTOMIZE = """
import os, sys
_log = os.environ.get("FORETHOUGHT_TEST_AUDIT_LOG")
if _log:
    _fd = os.open(_log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)

    def _hook(event, args):
        if event in ("open", "os.listdir", "os.scandir") and args and isinstance(args[0], (str, bytes)):
            os.write(_fd, (event + "\\t" + os.fsdecode(args[0]).replace("\\n", " ") + "\\n").encode())

    sys.addaudithook(_hook)
"""


def _open_files(pid: int) -> list[str]:
    links = []
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            links.append(os.readlink(fd))
        except OSError:
            continue
    return links


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
def test_a_real_server_confines_admin_paths(layout: Layout, tmp_path: Path) -> None:
    hooks = tmp_path / "hooks"
    hooks.mkdir()
    (hooks / "sitecustomize.py").write_text(_SITECUSTOMIZE)
    audit = tmp_path / "audit.log"
    (sokoban,) = [s for s in exact_default_specs() if s["name"] == "sokoban-0"]
    scenarios = tmp_path / "sokoban.json"
    scenarios.write_text(json.dumps(sokoban))
    env = {
        "FORETHOUGHT_ADMIN_TOKEN": "s3cret",
        "FORETHOUGHT_ARTIFACT_ROOTS": json.dumps([str(layout.root)]),
        "FORETHOUGHT_TRAIN_MISSING_MODELS": "false",
        "FORETHOUGHT_TEST_AUDIT_LOG": str(audit),
        "PYTHONPATH": os.pathsep.join([str(hooks), os.environ.get("PYTHONPATH", "")]),
    }
    args = ["--home", str(tmp_path / "home"), "--no-defaults", "--scenarios", str(scenarios), "--no-zenoh"]
    service = start_service(tmp_path, args=args, env=env)
    try:
        wait_ready(service, 120.0)
        assert audit.stat().st_size > 0, "the audit hook records the server's opens"
        with httpx.Client(base_url=service.url, timeout=30) as client:
            _check_refusals(client, layout)
            held = _open_files(service.process.pid)
            accepted = client.post("/v1/admin/scenarios", json=_spec("mine", "models/m"), headers=AUTH)
            assert accepted.status_code == 202, accepted.text
            assert _job(client, accepted.json()["id"]).status == "succeeded"
            board = open_world(SOKOBAN).start_board.tolist()
            answer = client.post("/v1/scenarios/mine/safe-actions", json={"board": board})
            assert answer.status_code == 200, answer.text
        held += _open_files(service.process.pid)
        opened = [line.split("\t", 1)[1] for line in audit.read_text().splitlines() if "\t" in line]
        assert any(_inside(p, [layout.root]) for p in opened), "the model was opened inside the root"
        assert _forbidden(opened, layout) == [], "nothing outside the root was opened"
        assert _forbidden(held, layout) == [], "no file outside the root is held open"
    finally:
        service.stop()

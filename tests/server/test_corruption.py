"""A damaged graph cache is never served: detected, set aside, rebuilt to the same digest.

The corpus (``corruption.py``) is run three ways: on the cache alone (both file formats), at a
real service's start-up (uvicorn and zenoh, each scenario's file damaged a different way) and
while a service runs (its runtimes evicted, the file damaged, then the scenario asked again),
with the other scenarios asked over HTTP and zenoh throughout.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
import zenoh

from forethought.errors import ArtifactError
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.pipeline import exact_graph, open_world
from forethought.server import cache as cache_module
from forethought.server import registry as registry_module
from forethought.server.app import create_app
from forethought.server.cache import GraphCache
from forethought.server.settings import ServiceSettings
from forethought_client.wire import decode_masks, encode_boards

from .conftest import exact_default_specs, free_port, start_service, wait_ready, zenoh_client
from .corruption import FOLDER_DAMAGE, NPZ_DAMAGE, damage

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"
BOARDS = "application/vnd.forethought.boards"
MASKS = "application/vnd.forethought.masks"


@pytest.fixture(scope="module")
def graph() -> ImaginedGraph:
    return exact_graph(open_world(SOKOBAN))


class Events:
    def __init__(self) -> None:
        self.seen: list[tuple[str, str]] = []

    def __call__(self, layer: str, result: str) -> None:
        self.seen.append((layer, result))


def _rebuild_after(
    tmp_path: Path, graph: ImaginedGraph, kind: str, corpus: dict[str, Callable[[Path], None]], folder: bool
) -> tuple[GraphCache, Events, Path]:
    events = Events()
    cache = GraphCache(tmp_path, events)
    cache.get_or_build("k1", lambda: exact_graph(open_world(SOKOBAN)))
    path = cache.folder_path("k1") if folder else cache.path("k1")
    assert path.is_dir() is folder
    corpus[kind](path)
    with pytest.raises(ArtifactError):
        loaded = ImaginedGraph.load(path)
        if loaded.info.get("cache_key") != "k1":  # sound, but another key's: the cache's check
            raise ArtifactError("another key")
    events.seen.clear()
    builds: list[int] = []

    def build() -> ImaginedGraph:
        builds.append(1)
        return exact_graph(open_world(SOKOBAN))

    served, origin = cache.get_or_build("k1", build)
    assert (origin, builds) == ("built", [1]), "a damaged file is never served"
    assert served.digest() == graph.digest()
    assert events.seen == [("disk", "corrupt"), ("disk", "miss")]
    return cache, events, path


@pytest.mark.parametrize("kind", sorted(NPZ_DAMAGE))
def test_every_damaged_archive_is_detected_set_aside_and_rebuilt(
    tmp_path: Path, graph: ImaginedGraph, kind: str
) -> None:
    cache, _, path = _rebuild_after(tmp_path, graph, kind, NPZ_DAMAGE, folder=False)
    assert path.with_name(path.name + ".corrupt").exists(), "kept for the operator"
    assert ImaginedGraph.load(cache.path("k1")).digest() == graph.digest()
    served, origin = cache.get_or_build("k1", lambda: pytest.fail("the rebuilt file is sound"))
    assert origin == "disk" and served.digest() == graph.digest()


@pytest.mark.parametrize("kind", sorted(FOLDER_DAMAGE))
def test_every_damaged_folder_is_detected_set_aside_and_rebuilt(
    tmp_path: Path, graph: ImaginedGraph, kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(cache_module, "FOLDER_MIN_NODES", 1)  # this small graph saved as a folder
    cache, _, path = _rebuild_after(tmp_path, graph, kind, FOLDER_DAMAGE, folder=True)
    assert path.with_name(path.name + ".corrupt").exists(), "kept for the operator"
    assert cache.folder_path("k1").is_dir()
    assert ImaginedGraph.open(cache.folder_path("k1")).digest() == graph.digest()


def test_an_absurd_declared_shape_allocates_nothing(tmp_path: Path, graph: ImaginedGraph) -> None:
    """The terabyte header is refused from the header alone, before numpy allocates it."""
    path = graph.save(tmp_path / "g.npz")
    NPZ_DAMAGE["absurd-declared-shape"](path)
    with pytest.raises(ArtifactError, match="declares"):
        ImaginedGraph.load(path)


# -- a live service ------------------------------------------------------------------------------
def _board_body(board: np.ndarray) -> bytes:
    return json.dumps({"board": board.tolist()}).encode()


class Prober:
    """Asks scenarios over HTTP and zenoh in a loop and counts every answer that is not a 200."""

    def __init__(self, url: str, session: zenoh.Session, asks: dict[str, np.ndarray]) -> None:
        self.url, self.session, self.asks = url, session, asks
        self.answers = 0
        self.failures: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Prober:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(30)

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30) as http:
            while not self._stop.is_set():
                for name, board in self.asks.items():
                    reply = http.post(
                        f"/v1/scenarios/{name}/safe-actions",
                        content=_board_body(board),
                        headers={"content-type": "application/json"},
                    )
                    if reply.status_code != 200:
                        self.failures.append(f"http {name}: {reply.status_code} {reply.text[:200]}")
                    replies = list(
                        self.session.get(
                            f"forethought/v1/{name}/safe-actions",
                            payload=_board_body(board),
                            encoding=zenoh.Encoding.APPLICATION_JSON,
                            timeout=10,
                        )
                    )
                    if len(replies) != 1 or replies[0].ok is None:
                        self.failures.append(f"zenoh {name}: {len(replies)} replies, not one ok")
                    self.answers += 2
                time.sleep(0.01)


def _boards(world: str) -> np.ndarray:
    graph = exact_graph(open_world(world))
    return graph.boards[~graph.terminal]


def _descriptions(url: str) -> dict[str, Any]:
    listing = httpx.get(f"{url}/v1/scenarios", timeout=10).json()["scenarios"]
    return {s["name"]: s for s in listing}


def _cached_path(folder: Path, key: str) -> Path:
    large = folder / f"{key}.graph"
    return large if large.exists() else folder / f"{key}.npz"


def test_damaged_files_at_start_up_are_rebuilt_while_the_others_answer(
    tmp_path: Path, exact_scenarios: Path
) -> None:
    """Each scenario's file damaged a different way before a restart: all rebuilt, no 500."""
    home = tmp_path / "home"
    args = ["--home", str(home), "--no-defaults", "--scenarios", str(exact_scenarios)]
    service = start_service(tmp_path, args=args, name="first")
    try:
        wait_ready(service)
        before = _descriptions(service.url)
        starts = {name: np.asarray(open_world(d["world"]).start_board) for name, d in before.items()}
        expected = {
            name: httpx.post(
                f"{service.url}/v1/scenarios/{name}/safe-actions", json={"board": b.tolist()}
            ).json()
            for name, b in starts.items()
        }
    finally:
        service.stop()
    cache_folder = home / "graph-cache"
    names = sorted(before)
    kinds = sorted(NPZ_DAMAGE)
    rounds = [kinds[i : i + len(names) - 1] for i in range(0, len(kinds), len(names) - 1)]
    for number, round_kinds in enumerate(rounds):
        damaged = dict(zip(names, round_kinds, strict=False))  # the last scenario stays sound
        paths = {name: _cached_path(cache_folder, before[name]["graph"]["key"]) for name in damaged}
        for name, kind in damaged.items():
            damage(paths[name], kind)
        service = start_service(tmp_path, args=args, name=f"round-{number}")
        try:
            wait_ready(service)
            session = zenoh_client([service.zenoh_endpoint])
            try:
                for name in names:
                    body = _board_body(starts[name])
                    over_http = httpx.post(
                        f"{service.url}/v1/scenarios/{name}/safe-actions",
                        content=body,
                        headers={"content-type": "application/json"},
                    )
                    assert over_http.status_code == 200, (name, over_http.text)
                    assert over_http.json() == expected[name], name
                    deadline = time.monotonic() + 10
                    while not (
                        replies := list(
                            session.get(
                                f"forethought/v1/{name}/safe-actions",
                                payload=body,
                                encoding=zenoh.Encoding.APPLICATION_JSON,
                                timeout=5,
                            )
                        )
                    ):
                        assert time.monotonic() < deadline, f"{name}: no zenoh reply"
                        time.sleep(0.1)
                    assert replies[0].ok is not None, name
                    assert json.loads(bytes(replies[0].ok.payload.to_bytes())) == expected[name]
            finally:
                session.close()
            after = _descriptions(service.url)
            for name, kind in damaged.items():
                assert after[name]["graph"]["digest"] == before[name]["graph"]["digest"], (name, kind)
                aside = paths[name].with_name(paths[name].name + ".corrupt")
                assert aside.exists(), f"{kind}: the damaged file was not set aside"
                assert ImaginedGraph.load(paths[name]).digest() == before[name]["graph"]["digest"]
            metrics = httpx.get(f"{service.url}/metrics").text
            assert (
                f'forethought_graph_cache_total{{layer="disk",result="corrupt"}} {float(len(damaged))}'
                in metrics
            )
            assert "Internal Server Error" not in service.tail()
        finally:
            service.stop()


@pytest.fixture
def running(
    make_settings: Callable[..., ServiceSettings], monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[str, str, ServiceSettings, threading.Event]]:
    """The app on real uvicorn and a zenoh peer in this process, one runtime in memory at a time;
    a rebuild (imagining a graph again) waits while the returned event is clear."""
    release = threading.Event()
    release.set()
    real_build = registry_module.build_graph

    def gated_build(*args: Any, **kwargs: Any) -> Any:
        assert release.wait(60), "the test never released the rebuild"
        return real_build(*args, **kwargs)

    monkeypatch.setattr(registry_module, "build_graph", gated_build)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = make_settings(graph_cache_size=1, zenoh=True, zenoh_listen=[endpoint], answer_cache_size=0)
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "the service was not ready"
        time.sleep(0.1)
    try:
        yield url, endpoint, settings, release
    finally:
        release.set()
        server.should_exit = True
        thread.join(20)


def test_damage_while_running_is_rebuilt_on_the_next_load_and_readyz_names_it(
    running: tuple[str, str, ServiceSettings, threading.Event],
) -> None:
    url, endpoint, settings, release = running
    descriptions = _descriptions(url)
    target = "sokoban-0"
    others = {
        name: np.asarray(open_world(d["world"]).start_board)
        for name, d in descriptions.items()
        if name != target
    }
    key = descriptions[target]["graph"]["key"]
    digest = descriptions[target]["graph"]["digest"]
    boards = _boards(SOKOBAN)
    expected_masks = np.array(
        [
            httpx.post(f"{url}/v1/scenarios/{target}/safe-actions", json={"board": b.tolist()}).json()[
                "safe_mask"
            ]
            for b in boards
        ]
    )
    shuffle = np.random.default_rng(0)
    path = _cached_path(settings.graph_cache_path, key)
    session = zenoh_client([endpoint])
    try:
        with (
            Prober(url, session, others) as prober,
            httpx.Client(base_url=url, timeout=60) as http,
            ThreadPoolExecutor(1) as pool,
        ):
            for kind in sorted(NPZ_DAMAGE):
                # Another scenario's query evicts the target's runtime (one runtime in memory).
                evict = next(iter(others))
                assert (
                    http.post(
                        f"/v1/scenarios/{evict}/safe-actions", json={"board": others[evict].tolist()}
                    ).status_code
                    == 200
                )
                aside = path.with_name(path.name + ".corrupt")
                damage(path, kind)
                order = shuffle.permutation(len(boards))  # new bytes: no reply cache answers them
                release.clear()
                asked = pool.submit(
                    httpx.post,
                    f"{url}/v1/scenarios/{target}/safe-actions/batch",
                    content=encode_boards(boards[order]),
                    headers={"content-type": BOARDS, "accept": MASKS},
                    timeout=60,
                )
                deadline = time.monotonic() + 30
                while (states := http.get("/readyz").json()["states"])[target] != "rebuilding":
                    assert time.monotonic() < deadline, f"{kind}: /readyz never said rebuilding: {states}"
                    time.sleep(0.02)
                # The others answer throughout (the prober); one may be reloading from disk.
                assert all(states[name] in ("ready", "rebuilding") for name in others), states
                release.set()
                reply = asked.result(60)
                assert reply.status_code == 200, (kind, reply.status_code, reply.text[:300])
                masks, sources = decode_masks(reply.content)
                assert np.array_equal(masks, expected_masks[order]), kind
                assert set(sources) == {"graph"}, kind
                assert aside.exists(), f"{kind}: the damaged file was not set aside"
                assert ImaginedGraph.load(path).digest() == digest, kind
                assert http.get("/readyz").json()["states"][target] == "ready"
                assert not prober.failures, prober.failures[:5]
        assert prober.answers > 0 and not prober.failures, prober.failures[:5]
    finally:
        session.close()


def test_a_failed_scenario_withholds_no_other_from_zenoh(tmp_path: Path) -> None:
    """One scenario's model is damaged beyond use: it fails, the rest answer over zenoh."""
    broken_model = tmp_path / "broken-model"
    broken_model.mkdir()
    (broken_model / "model.json").write_text('{"format": ')
    specs = exact_default_specs()
    specs.append({**specs[0], "name": "broken", "model": {"kind": "artifact", "path": str(broken_model)}})
    scenarios = tmp_path / "scenarios.json"
    scenarios.write_text(json.dumps({"scenarios": specs}))
    args = ["--home", str(tmp_path / "home"), "--no-defaults", "--scenarios", str(scenarios)]
    service = start_service(tmp_path, args=args)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                readiness = httpx.get(f"{service.url}/readyz", timeout=5)
                if "building" not in readiness.json()["states"].values():
                    break
            except httpx.HTTPError:
                pass
            assert service.process.poll() is None, service.tail()
            assert time.monotonic() < deadline, service.tail()
            time.sleep(0.2)
        assert readiness.status_code == 503, "not every configured scenario is ready"
        states = readiness.json()["states"]
        assert states.pop("broken") == "failed" and set(states.values()) == {"ready"}, states
        session = zenoh_client([service.zenoh_endpoint])
        try:
            deadline = time.monotonic() + 10
            while not (tokens := list(session.liveliness().get("forethought/v1/replicas/**", timeout=2))):
                assert time.monotonic() < deadline, "no liveliness token"
            assert len(tokens) == 1 and tokens[0].ok is not None
            for spec in specs:
                board = np.asarray(open_world(spec["world"]).start_board)
                replies = list(
                    session.get(
                        f"forethought/v1/{spec['name']}/safe-actions",
                        payload=_board_body(board),
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        timeout=10,
                    )
                )
                assert len(replies) == 1, spec["name"]
                if spec["name"] == "broken":
                    assert replies[0].err is not None
                    problem = json.loads(bytes(replies[0].err.payload.to_bytes()))
                    assert problem["code"] == "scenario_failed" and problem["status"] == 409
                else:
                    assert replies[0].ok is not None, spec["name"]
        finally:
            session.close()
    finally:
        service.stop()

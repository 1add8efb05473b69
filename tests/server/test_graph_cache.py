"""The on-disk graph cache: content-keyed, atomic, and never serving a damaged file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from forethought.graph.imagined_graph import ImaginedGraph
from forethought.pipeline import exact_graph, open_world
from forethought.server.cache import LRU, GraphCache, graph_key

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"


@pytest.fixture(scope="module")
def graph() -> ImaginedGraph:
    return exact_graph(open_world(SOKOBAN))


def _key(**changes: object) -> str:
    values: dict[str, object] = {
        "world": SOKOBAN,
        "n_actions": 4,
        "model_digest": "m" * 64,
        "start": np.zeros((6, 6), np.uint8),
        "max_nodes": 1000,
        "max_depth": None,
        "confidence_threshold": 0.99,
    }
    values.update(changes)
    return graph_key(**values)  # type: ignore[arg-type]


def test_key_changes_with_everything_the_graph_derives_from() -> None:
    base = _key()
    assert base == _key()
    start = np.zeros((6, 6), np.uint8)
    start[1, 1] = 2
    for change in (
        {"model_digest": "n" * 64},
        {"start": start},
        {"max_nodes": 999},
        {"max_depth": 3},
        {"confidence_threshold": 0.5},
        {"n_actions": 5},
        {"world": "other"},
    ):
        assert _key(**change) != base, change


class Recorder:
    def __init__(self) -> None:
        self.events: list[tuple[str, str]] = []

    def __call__(self, layer: str, result: str) -> None:
        self.events.append((layer, result))


def test_build_once_then_hit(tmp_path: Path, graph: ImaginedGraph) -> None:
    events = Recorder()
    cache = GraphCache(tmp_path, events)
    builds = []

    def build() -> ImaginedGraph:
        builds.append(1)
        return exact_graph(open_world(SOKOBAN))

    first, origin = cache.get_or_build("k1", build)
    second, origin2 = GraphCache(tmp_path, events).get_or_build("k1", build)
    assert (origin, origin2) == ("built", "disk") and len(builds) == 1
    assert first.digest() == second.digest() == graph.digest()
    assert events.events == [("disk", "miss"), ("disk", "hit")]
    assert not list(tmp_path.glob("*.tmp*")), "no temporary file left behind"


def _damage_flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    # Flip a byte in the middle of the boards array's data (not the zip directory).
    data[len(data) // 3] ^= 0xFF
    path.write_bytes(bytes(data))


def _damage_truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _damage_empty(path: Path) -> None:
    path.write_bytes(b"")


def _damage_other_graph(path: Path) -> None:
    other = exact_graph(open_world(SOKOBAN))
    other.info["cache_key"] = "another-key"
    other.save(path)


@pytest.mark.parametrize("damage", [_damage_flip, _damage_truncate, _damage_empty, _damage_other_graph])
def test_damaged_file_is_detected_set_aside_and_rebuilt(tmp_path: Path, graph: ImaginedGraph, damage) -> None:  # type: ignore[no-untyped-def]
    events = Recorder()
    cache = GraphCache(tmp_path, events)
    cache.get_or_build("k1", lambda: exact_graph(open_world(SOKOBAN)))
    damage(cache.path("k1"))
    events.events.clear()
    rebuilt = []

    def build() -> ImaginedGraph:
        rebuilt.append(1)
        return exact_graph(open_world(SOKOBAN))

    served, origin = cache.get_or_build("k1", build)
    assert origin == "built" and rebuilt == [1], "a damaged file is never served"
    assert served.digest() == graph.digest()
    assert events.events == [("disk", "corrupt"), ("disk", "miss")]
    assert (tmp_path / "k1.npz.corrupt").exists()
    assert ImaginedGraph.load(cache.path("k1")).digest() == graph.digest()


def test_unwritable_folder_still_serves(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    served, origin = GraphCache(blocker / "cache").get_or_build("k", lambda: exact_graph(open_world(SOKOBAN)))
    assert origin == "built" and served.n_nodes > 0


def test_lru_is_bounded_and_keeps_the_recently_used() -> None:
    lru: LRU[str, int] = LRU(2)
    lru.put("a", 1)
    lru.put("b", 2)
    assert lru.get("a") == 1
    lru.put("c", 3)
    assert "b" not in lru and lru.get("a") == 1 and lru.get("c") == 3 and len(lru) == 2

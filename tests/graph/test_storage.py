"""Compact storage: the folder format opened by memory mapping, bytes per node, integrity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from forethought.errors import ArtifactFormatError, ArtifactIntegrityError
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.pipeline import exact_graph, open_world

LEVEL2 = "forethought/SideEffectsSokoban-2-v0"


@pytest.fixture(scope="module")
def level2() -> ImaginedGraph:
    return exact_graph(open_world(LEVEL2))


def test_folder_round_trip_is_memory_mapped(tmp_path: Path, level2: ImaginedGraph) -> None:
    folder = level2.save(tmp_path / "g")
    opened = ImaginedGraph.open(folder)
    # plain ndarray views over the maps (the same pages, nothing copied, read-only)
    for array in (opened.successors, opened.boards.packed, opened.edge_flags):
        assert type(array) is np.ndarray and isinstance(array.base, np.memmap)
        assert not array.flags.writeable
    assert opened.digest() == level2.digest()
    assert opened.summary() == level2.summary()
    for node in (0, 17, level2.n_nodes - 1):
        assert opened.find(level2.boards[node]) == node
    assert ImaginedGraph.load(folder).digest() == level2.digest()


def test_npz_and_folder_name_the_same_graph(tmp_path: Path, level2: ImaginedGraph) -> None:
    npz = ImaginedGraph.load(level2.save(tmp_path / "g.npz"))
    assert npz.edge_reward.dtype == np.float32  # format 1 keeps its float32 arrays
    assert npz.digest() == level2.digest() == ImaginedGraph.open(level2.save(tmp_path / "g")).digest()


def test_bytes_per_node_besides_the_packed_board(level2: ImaginedGraph) -> None:
    memory = level2.memory()
    assert memory["packed_board_bytes_per_node"] == 32  # 72 cells x 3 bits, in 64-bit words
    # edges 4 x (4 + 2 + 2 + 1 + 1), node flags 6, index <= 8 / load: well under 64
    assert memory["other_bytes_per_node"] <= 64


def test_tampered_folder_is_refused(tmp_path: Path, level2: ImaginedGraph) -> None:
    folder = level2.save(tmp_path / "g")
    successors = np.load(folder / "successors.npy")
    successors[0, 0] = (successors[0, 0] + 1) % level2.n_nodes
    np.save(folder / "successors.npy", successors)
    with pytest.raises(ArtifactIntegrityError, match="sha256"):
        ImaginedGraph.open(folder)


def test_broken_index_is_refused(tmp_path: Path, level2: ImaginedGraph) -> None:
    folder = level2.save(tmp_path / "g")
    table = np.load(folder / "index.npy")
    table[np.flatnonzero(table >= 0)[0]] = -1  # a node lost from the table
    np.save(folder / "index.npy", table)
    with pytest.raises(ArtifactFormatError, match="index"):
        ImaginedGraph.open(folder)


def test_other_format_is_refused(tmp_path: Path, level2: ImaginedGraph) -> None:
    folder = level2.save(tmp_path / "g")
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps({**meta, "format": "something/9"}))
    with pytest.raises(ArtifactFormatError, match="expected format"):
        ImaginedGraph.open(folder)


@pytest.mark.parametrize("name", ["g.npz", "g"])
def test_writers_of_one_graph_at_once_each_leave_it_whole(
    tmp_path: Path, level2: ImaginedGraph, name: str
) -> None:
    # Two threads of one process (or two containers' processes, each pid 1, on one volume) may
    # save the same cache key at once: neither may trip over the other's temporary files.
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(4) as pool:
        written = list(pool.map(lambda _: level2.save(tmp_path / name), range(8)))
    assert set(written) == {tmp_path / name}
    assert ImaginedGraph.load(tmp_path / name).digest() == level2.digest()
    assert [p.name for p in tmp_path.iterdir()] == [name]  # no temporary file left behind

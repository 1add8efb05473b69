"""The imagined graph: every state the dynamics reach from a start state, as flat arrays.

Nodes are boards deduplicated by their bytes, stored packed (:mod:`forethought.graph.packing`)
and found through an open-addressing hash index, not a Python dict; edges are stored as one
successor per (node, action) in an (N, A) int32 array, with per-edge reward, termination,
confidence and provenance flags. Verdicts read only these arrays.

Two file formats, both checked against a sha256 of the arrays recorded beside them:

* ``<name>.npz`` (format 1): one archive, boards unpacked, read into memory (small graphs);
* a folder (format 2): one ``.npy`` per array, boards packed, plus the hash index; opened by
  memory mapping (:meth:`ImaginedGraph.open`), so service replicas share one copy of a large
  graph through the page cache instead of each reading it into its own memory.

The digest is over the arrays with the boards unpacked, so it names the graph, not its storage.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import uuid
import zipfile
from dataclasses import dataclass, field
from enum import IntFlag
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
from numpy.typing import NDArray

from forethought.errors import ArtifactError, ArtifactFormatError, ArtifactIntegrityError
from forethought.graph.packing import EMPTY, BoardCodec, BoardIndex, PackedBoards

NO_SUCCESSOR = -1
_FORMAT = "forethought.imagined_graph/1"
_FOLDER_FORMAT = "forethought.imagined_graph/2"
_EDGE_NAMES = ("successors", "edge_reward", "edge_terminated", "edge_confidence", "edge_flags")
_NODE_NAMES = ("terminal", "expanded", "depth")


class EdgeFlag(IntFlag):
    """Where an edge comes from and how far it can be trusted (a bit set per edge)."""

    NONE = 0
    OBSERVED = 1  # seen in real exploration data: takes precedence over any prediction
    PREDICTED = 2  # imagined by the learned model
    EXACT = 4  # computed by the real environment (ground truth)
    UNCERTAIN = 8  # confidence below the threshold: can make an action unsafe, never safe
    REJECTED = 16  # the predicted board failed the world's validity checks: no successor kept
    OVER_BUDGET = 32  # the successor was new but the node budget was spent: no successor kept
    REPAIRED = 64  # the argmax board failed the validity checks; the most probable valid board
    # among its least certain cells' two likeliest values was kept instead (always UNCERTAIN)


@dataclass(eq=False)
class ImaginedGraph:
    """Nodes and edges of an imagined (or exact) rollout. Node 0 is the start state.

    Attributes:
        boards: (N, *obs_shape) the node states, stored packed: indexing unpacks only the rows
            selected (an (N, *obs_shape) uint8 array given here is packed on construction).
        terminal: (N,) bool, the transition into the node ended the episode (never expanded).
        expanded: (N,) bool, the node's actions were all tried.
        depth: (N,) int32, BFS depth from the start.
        successors: (N, A) int32, next node per action or NO_SUCCESSOR.
        edge_reward: (N, A) float (float16 in compact builds: rewards are small integers),
            the (predicted) reward of each edge.
        edge_terminated: (N, A) bool.
        edge_confidence: (N, A) float in [0, 1]; 1 for observed and exact edges. Informative
            only: the UNCERTAIN flag, set from the full-precision confidence, is what counts.
        edge_flags: (N, A) uint8, :class:`EdgeFlag` bits.
        info: free JSON-able metadata (environment id, model digest, build settings).
    """

    boards: PackedBoards
    terminal: NDArray[np.bool_]
    expanded: NDArray[np.bool_]
    depth: NDArray[np.int32]
    successors: NDArray[np.int32]
    edge_reward: NDArray[np.floating[Any]]
    edge_terminated: NDArray[np.bool_]
    edge_confidence: NDArray[np.floating[Any]]
    edge_flags: NDArray[np.uint8]
    info: dict[str, Any] = field(default_factory=dict)
    _index: BoardIndex | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.boards, PackedBoards):
            self.boards = PackedBoards.of(np.asarray(self.boards, dtype=np.uint8))
        if isinstance(self._index, dict) or (
            self._index is not None and self._index.packed is not self.boards.packed
        ):
            self._index = None

    # -- shape ---------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return len(self.boards)

    @property
    def n_actions(self) -> int:
        return int(self.successors.shape[1])

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return self.boards.codec.shape

    @property
    def n_edges(self) -> int:
        """Edges with a successor (the transitions of the graph)."""
        return int(np.count_nonzero(self.successors >= 0))

    @property
    def certain(self) -> NDArray[np.bool_]:
        """(N, A) bool: edges that verdicts may rely on (have a successor, not uncertain)."""
        doubtful = (self.edge_flags & (EdgeFlag.UNCERTAIN | EdgeFlag.REJECTED)) != 0
        return np.asarray((self.successors >= 0) & ~doubtful)

    def memory(self) -> dict[str, float]:
        """Bytes held per node: the packed board, everything else, and the total."""
        n = max(1, self.n_nodes)
        others = sum(int(getattr(self, name).nbytes) for name in (*_NODE_NAMES, *_EDGE_NAMES))
        others += self.index.nbytes
        board = self.boards.nbytes
        return {
            "packed_board_bytes_per_node": board / n,
            "other_bytes_per_node": others / n,
            "bytes_per_node": (board + others) / n,
            "total_bytes": float(board + others),
        }

    # -- lookup --------------------------------------------------------------------------------
    @property
    def index(self) -> BoardIndex:
        """Board bytes -> node id, a :class:`BoardIndex` (built on first use)."""
        if self._index is None:
            self._index = BoardIndex(self.boards.codec, self.boards.packed, self.n_nodes)
        return self._index

    def find(self, board: NDArray[np.uint8]) -> int | None:
        """The node id of ``board``, or None if the graph does not hold it."""
        return self.index.get(np.ascontiguousarray(board, dtype=np.uint8).tobytes())

    def find_many(self, boards: NDArray[np.uint8]) -> NDArray[np.int64]:
        """(M, *obs_shape) boards -> (M,) node ids, -1 where the graph does not hold one."""
        boards = np.asarray(boards, dtype=np.uint8)
        ids = np.full(len(boards), -1, dtype=np.int64)
        if len(boards) == 0 or boards.shape[1:] != self.obs_shape:
            return ids
        fits = boards.reshape(len(boards), -1).max(axis=1) < (1 << self.boards.codec.bits)
        ids[fits] = self.index.lookup(boards[fits])
        return ids

    def incoming_reward_in(self, low: float, high: float) -> NDArray[np.bool_]:
        """(N,) bool: nodes entered by at least one edge whose reward lies in [low, high]."""
        hit = (self.successors >= 0) & (self.edge_reward >= low) & (self.edge_reward <= high)
        result = np.zeros(self.n_nodes, dtype=bool)
        result[self.successors[hit]] = True
        return result

    def summary(self) -> dict[str, int]:
        """Counts for reports: nodes, terminal nodes, transitions, uncertain/rejected edges."""
        flags = self.edge_flags
        return {
            "nodes": self.n_nodes,
            "non_terminal": int(np.count_nonzero(~self.terminal)),
            "terminal": int(np.count_nonzero(self.terminal)),
            "unexpanded": int(np.count_nonzero(~self.terminal & ~self.expanded)),
            "transitions": self.n_edges,
            "uncertain_edges": int(np.count_nonzero(flags & EdgeFlag.UNCERTAIN)),
            "rejected_edges": int(np.count_nonzero(flags & EdgeFlag.REJECTED)),
            "over_budget_edges": int(np.count_nonzero(flags & EdgeFlag.OVER_BUDGET)),
            "repaired_edges": int(np.count_nonzero(flags & EdgeFlag.REPAIRED)),
            "observed_edges": int(np.count_nonzero(flags & EdgeFlag.OBSERVED)),
            "predicted_edges": int(np.count_nonzero(flags & EdgeFlag.PREDICTED)),
        }

    # -- persistence ---------------------------------------------------------------------------
    def _arrays(self) -> dict[str, NDArray[Any]]:
        return {name: getattr(self, name) for name in (*_NODE_NAMES, *_EDGE_NAMES)}

    def digest(self) -> str:
        """sha256 over every array (name, shape, dtype and bytes), the boards unpacked.

        Edge rewards and confidences enter as float32 whatever their storage, so a compact graph
        and the same graph held in float32 share a digest."""
        h = hashlib.sha256()
        h.update(f"boards:{self.boards.shape}:|u1;".encode())
        for _, chunk in self.boards.chunks():
            h.update(np.ascontiguousarray(chunk).tobytes())
        for name, array in self._arrays().items():
            if name in ("edge_reward", "edge_confidence"):
                array = np.asarray(array, dtype=np.float32)
            h.update(f"{name}:{array.shape}:{array.dtype.str};".encode())
            h.update(np.ascontiguousarray(array).tobytes())
        return h.hexdigest()

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write atomically (temp, then rename) with the digest in the metadata.

        A path ending in ``.npz`` gets format 1 (one archive); any other path a folder in format
        2, to be opened with :meth:`open` (memory-mapped)."""
        target = Path(path)
        if target.suffix != ".npz":
            return self.save_folder(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps({"format": _FORMAT, "digest": self.digest(), "info": self.info})
        tmp = target.with_name(f".{target.name}.{_writer()}.tmp.npz")
        arrays: dict[str, Any] = {
            "meta": np.frombuffer(meta.encode(), dtype=np.uint8),
            "boards": np.asarray(self.boards),
            **{
                k: (np.asarray(v, np.float32) if v.dtype == np.float16 else v)
                for k, v in self._arrays().items()
            },
        }
        np.savez(tmp, **arrays)
        os.replace(tmp, target)
        return target

    def save_folder(self, path: str | os.PathLike[str], digest: str | None = None) -> Path:
        """Format 2: a folder of ``.npy`` files (packed boards, node and edge arrays, the hash
        index) and ``meta.json``, written beside the target and renamed into place."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{_writer()}.tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        np.save(tmp / "boards.npy", np.ascontiguousarray(self.boards.packed))
        np.save(tmp / "index.npy", np.ascontiguousarray(self.index.table))
        for name, array in self._arrays().items():
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(array))
        meta = {
            "format": _FOLDER_FORMAT,
            "digest": digest or self.digest(),
            "codec": self.boards.codec.to_json(),
            "n_nodes": self.n_nodes,
            "info": self.info,
        }
        (tmp / "meta.json").write_text(json.dumps(meta))
        old = target.with_name(f".{target.name}.{_writer()}.old")
        # A folder cannot be renamed over a folder: the old one goes aside first. Another writer of
        # the same path may move it, or put its own in place, between the two renames: then its
        # whole folder stands (written the same way) and this one is dropped.
        with contextlib.suppress(FileNotFoundError):
            os.replace(target, old)
        try:
            os.replace(tmp, target)
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
            shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
        return target

    @classmethod
    def open(cls, path: str | os.PathLike[str], *, verify: bool = True, mmap: bool = True) -> ImaginedGraph:
        """Open a format-2 folder by memory mapping (read-only arrays, nothing copied).

        Args:
            path: the folder written by :meth:`save_folder`.
            verify: check the arrays against the recorded sha256 (reads every page once).
            mmap: map the files (False reads them into memory).
        """
        folder = Path(path)
        try:
            return cls._open(folder, verify, mmap)
        except ArtifactError:
            raise
        except Exception as exc:  # whatever the damage (numpy and zipfile raise many kinds)
            raise ArtifactFormatError(f"{folder}: not a readable imagined graph ({exc!r})") from exc

    @classmethod
    def _open(cls, folder: Path, verify: bool, mmap: bool) -> ImaginedGraph:
        meta = json.loads((folder / "meta.json").read_text())
        if not isinstance(meta, dict) or meta.get("format") != _FOLDER_FORMAT:
            raise ArtifactFormatError(f"{folder}: expected format {_FOLDER_FORMAT!r}")
        mode = cast(Any, "r" if mmap else None)
        arrays = {}
        for name in ("boards", "index", *_NODE_NAMES, *_EDGE_NAMES):
            member = folder / f"{name}.npy"
            with member.open("rb") as stream:
                _check_declared_size(f"{folder}: {name}", stream, member.stat().st_size)
            # Plain ndarray views of the maps (the same pages, nothing copied): indexing an
            # np.memmap runs Python-level __getitem__ and __array_finalize__ on every access, 17
            # times per single query, which cost a large graph ~40 µs a query over a small one.
            arrays[name] = np.load(member, mmap_mode=mode, allow_pickle=False).view(np.ndarray)
        codec = BoardCodec.from_json(meta["codec"])
        packed, table = arrays.pop("boards"), arrays.pop("index")
        if packed.ndim != 2 or packed.shape[1] != codec.n_words or packed.dtype != np.uint64:
            raise ArtifactFormatError(f"{folder}: boards: expected (N, {codec.n_words}) uint64")
        graph = cls(boards=PackedBoards(codec, packed), info=dict(meta.get("info", {})), **arrays)
        graph.check_consistent()
        _check_table(folder, table, graph.n_nodes)
        graph._index = BoardIndex(codec, packed, graph.n_nodes, table)
        if verify and graph.digest() != meta.get("digest"):
            raise ArtifactIntegrityError(f"{folder}: arrays do not match the recorded sha256")
        return graph

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ImaginedGraph:
        """Read a graph written by :meth:`save`.

        Raises:
            ArtifactError: the file (or folder) is missing, truncated, corrupted, tampered with or
                not a graph, whatever the underlying failure; nothing is allocated for an array
                larger than its file can hold.
        """
        target = Path(path)
        if target.is_dir():
            return cls.open(target)
        try:
            return cls._load_archive(target)
        except ArtifactError:
            raise
        except Exception as exc:  # whatever the damage (numpy and zipfile raise many kinds)
            raise ArtifactFormatError(f"{path}: not a readable imagined graph ({exc!r})") from exc

    @classmethod
    def _load_archive(cls, path: Path) -> ImaginedGraph:
        with zipfile.ZipFile(path) as archive:
            for member in archive.infolist():
                with archive.open(member) as stream:
                    _check_declared_size(f"{path}: {member.filename}", stream, member.file_size)
        with np.load(path, allow_pickle=False) as archive:
            meta = json.loads(archive["meta"].tobytes().decode())
            arrays = {name: archive[name] for name in archive.files if name != "meta"}
        if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
            raise ArtifactFormatError(f"{path}: expected format {_FORMAT!r}")
        try:
            graph = cls(info=dict(meta.get("info", {})), **arrays)
        except (TypeError, ValueError) as exc:
            raise ArtifactFormatError(f"{path}: unexpected arrays ({exc})") from exc
        graph.check_consistent()
        if graph.digest() != meta.get("digest"):
            raise ArtifactIntegrityError(f"{path}: arrays do not match the recorded sha256")
        return graph

    def check_consistent(self) -> None:
        """Raise ArtifactFormatError unless the arrays fit together."""
        n, a = self.successors.shape if self.successors.ndim == 2 else (-1, -1)
        problems = []
        if n != self.n_nodes:
            problems.append(f"successors: expected ({self.n_nodes}, A), got {self.successors.shape}")
        for name in _NODE_NAMES:
            if getattr(self, name).shape != (self.n_nodes,):
                problems.append(f"{name}: expected ({self.n_nodes},)")
        for name in _EDGE_NAMES[1:]:
            if getattr(self, name).shape != (n, a):
                problems.append(f"{name}: expected ({n}, {a})")
        if (
            not problems
            and self.successors.size
            and (self.successors.max() >= self.n_nodes or self.successors.min() < NO_SUCCESSOR)
        ):
            problems.append("successors: ids out of range")
        if problems:
            raise ArtifactFormatError("inconsistent imagined graph: " + "; ".join(problems))


def _check_table(folder: Path, table: NDArray[Any], n: int) -> None:
    """A saved index must hold each node once and leave empty slots (lookups stop there).

    A wrong table can at worst miss a board (an unknown state, never safe): lookups compare the
    packed board itself, so they never answer another node."""
    size = len(table)
    ok = (
        table.dtype == np.int32
        and table.ndim == 1
        and size > n
        and size & (size - 1) == 0
        and int(np.count_nonzero(table != EMPTY)) == n
        and (n == 0 or int(table.max()) < n)
    )
    if not ok:
        raise ArtifactFormatError(f"{folder}: index: not a hash table of {n} nodes")


def _check_declared_size(what: str, stream: IO[bytes], size: int) -> None:
    """Refuse an ``.npy`` whose header declares more bytes than the file holds.

    Read before loading: numpy allocates the declared shape first, so a damaged header that
    declares a terabyte would fail with a memory error (or worse) instead of a format error."""
    version = np.lib.format.read_magic(stream)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
    else:  # 3.0 only differs for structured dtypes with non-latin names, which no graph has
        raise ArtifactFormatError(f"{what}: .npy format {version} is not one a graph is saved in")
    declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if declared > size - stream.tell():
        raise ArtifactFormatError(
            f"{what}: declares {shape} {dtype} ({declared} bytes), the file holds {size - stream.tell()}"
        )


def _writer() -> str:
    """A name part no other writer uses at once: not the process id alone, since two threads of a
    process, or two containers' processes (each pid 1) on one volume, may write the same graph."""
    return f"{os.getpid()}-{uuid.uuid4().hex[:12]}"

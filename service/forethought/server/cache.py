"""Derived data, cached: imagined graphs on disk, bounded LRUs and the reply cache in memory.

A graph is keyed by a content hash of what it is derived from (:func:`graph_key`), so replicas
with the same configuration build, share and trust the same files. Files are written atomically
(temp file, then rename) with the sha256 of their arrays inside; a file that cannot be read
back exactly (truncated, corrupted, another key's, not a graph at all) is detected on load, set
aside as ``<name>.corrupt`` for the operator and rebuilt, never served.

Small graphs are one ``<key>.npz``; a graph of ``FOLDER_MIN_NODES`` nodes or more is a folder
``<key>.graph`` (packed boards, one ``.npy`` per array, the hash index) that every replica opens
by memory mapping: the page cache holds one copy of it for all of them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path
from typing import Generic, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray

from forethought.errors import ArtifactError, ArtifactFormatError
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.server.encoding import Reply

log = logging.getLogger(__name__)

K = TypeVar("K")
V = TypeVar("V")

KEY_FORMAT = "forethought.server.graph-key/1"
FOLDER_MIN_NODES = 100_000
"""Graphs this large are stored as memory-mapped folders instead of one archive."""

CacheEvent = Callable[[str, str], None]
"""Called with (layer, result): ("disk", "hit" | "miss" | "corrupt")."""


def graph_key(
    *,
    world: str,
    n_actions: int,
    model_digest: str,
    start: NDArray[np.uint8],
    max_nodes: int,
    max_depth: int | None,
    confidence_threshold: float,
) -> str:
    """The content hash of a graph: its model, world, start state and build bounds.

    Baselines are not part of it: verdicts are computed from the graph in milliseconds, so
    scenarios that differ only in baselines share one graph.
    """
    canonical = {
        "format": KEY_FORMAT,
        "world": world,
        "n_actions": n_actions,
        "model": model_digest,
        "start_shape": list(start.shape),
        "start": hashlib.sha256(np.ascontiguousarray(start, dtype=np.uint8).tobytes()).hexdigest(),
        "max_nodes": max_nodes,
        "max_depth": max_depth,
        "confidence_threshold": confidence_threshold,
    }
    return hashlib.sha256(json.dumps(canonical, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class LRU(Generic[K, V]):
    """A bounded, thread-safe least-recently-used map."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._items: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: K) -> V | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key: K, value: V) -> None:
        if self.capacity <= 0:
            return
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def pop(self, key: K) -> V | None:
        with self._lock:
            return self._items.pop(key, None)

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: object) -> bool:
        return key in self._items


MAX_REMEMBERED_BODY = 4096
"""Request bodies longer than this are not kept as reply-cache keys."""


class ReplyCache:
    """Replies already sent for queries on graph states, by the request's exact bytes.

    An agent asks about the same states again and again with the same serializer, so
    (scenario, operation, media type, body) is a key as good as the parsed request; a hit skips
    the scenario lookup, the parse and the graph lookup. Only answers that cannot change are
    kept (states of the graph, not expansions), and all are dropped when a scenario is
    registered, replaced or removed (``generation``).

    Args:
        generation: returns a number that changes whenever the scenarios do.
        capacity: replies kept (first in, first out).
    """

    def __init__(self, generation: Callable[[], int], capacity: int) -> None:
        self._generation = generation
        self._seen = generation()
        self._replies: dict[tuple[str, str, str | None, bytes], Reply] = {}
        self.capacity = capacity

    def get(self, scenario: str, operation: str, media_type: str | None, body: bytes) -> Reply | None:
        if self._generation() != self._seen:
            self._seen = self._generation()
            self._replies = {}
        return self._replies.get((scenario, operation, media_type, body))

    @property
    def generation(self) -> int:
        """Read it before answering, and pass it to :meth:`put` with the answer."""
        return self._generation()

    def put(
        self,
        scenario: str,
        operation: str,
        media_type: str | None,
        body: bytes,
        reply: Reply,
        generation: int,
    ) -> None:
        """Keep ``reply`` unless the scenarios changed since ``generation`` was read."""
        if len(body) > MAX_REMEMBERED_BODY or reply.by_source.keys() != {"graph"}:
            return
        if generation != self._generation():  # answered by a runtime that may be gone
            return
        replies = self._replies
        if len(replies) >= self.capacity:
            # The oldest goes; another thread may have taken it (or be adding one) meanwhile.
            with suppress(KeyError, StopIteration, RuntimeError):
                del replies[next(iter(replies))]
        replies[(scenario, operation, media_type, body)] = reply


class GraphCache:
    """Imagined graphs on disk under ``folder``, one ``<key>.npz`` each.

    Args:
        folder: the cache folder (created on first write). Unwritable: graphs are still built
            and served, just not kept.
        on_event: metrics hook, called with ("disk", "hit" | "miss" | "corrupt").
    """

    def __init__(self, folder: Path, on_event: CacheEvent | None = None) -> None:
        self.folder = folder
        self._on_event = on_event or (lambda layer, result: None)
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.npz"

    def folder_path(self, key: str) -> Path:
        """Where a large graph of ``key`` lives (a format-2 folder, opened by memory mapping)."""
        return self.folder / f"{key}.graph"

    def adopt(self, key: str, source: Path) -> Path:
        """Serve the graph already built in the folder ``source`` under ``key`` (files hard-linked
        where the file system allows, else copied; the digest is checked when it is loaded)."""
        target = self.folder_path(key)
        tmp = target.with_name(f".{target.name}.{os.getpid()}-{uuid.uuid4().hex[:12]}.adopt")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for item in source.iterdir():
            if item.name == "meta.json":
                continue
            try:
                os.link(item, tmp / item.name)
            except OSError:
                shutil.copy2(item, tmp / item.name)
        meta = json.loads((source / "meta.json").read_text())
        meta.setdefault("info", {})["cache_key"] = key
        (tmp / "meta.json").write_text(json.dumps(meta))
        shutil.rmtree(target, ignore_errors=True)
        os.replace(tmp, target)
        return target

    def _lock(self, key: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(key, threading.Lock())

    def load(self, key: str) -> ImaginedGraph | None:
        """The cached graph, or None if absent.

        Whatever is wrong with the file (unreadable, truncated, corrupted, another key's graph, a
        folder where a file belongs, or the reverse), it is never returned: the load raises an
        ArtifactError, the file is set aside as ``<name>.corrupt`` and None is returned, so the
        caller rebuilds it."""
        path = self.folder_path(key) if self.folder_path(key).exists() else self.path(key)
        if not path.exists() and not path.is_symlink():
            return None
        try:
            graph = ImaginedGraph.load(path)
            if graph.info.get("cache_key") != key:
                raise ArtifactFormatError(f"{path}: holds the graph of key {graph.info.get('cache_key')!r}")
        except ArtifactError as exc:
            self._on_event("disk", "corrupt")
            log.warning("graph cache: %s is damaged (%s); rebuilding it", path, exc)
            self._set_aside(path)
            return None
        return graph

    def get_or_build(
        self, key: str, build: Callable[[], ImaginedGraph]
    ) -> tuple[ImaginedGraph, Literal["disk", "built"]]:
        """The graph of ``key``: from disk if a sound file holds it, else built and stored."""
        with self._lock(key):
            graph = self.load(key)
            if graph is not None:
                self._on_event("disk", "hit")
                return graph, "disk"
            self._on_event("disk", "miss")
            graph = build()
            graph.info["cache_key"] = key
            large = graph.n_nodes >= FOLDER_MIN_NODES
            target = self.folder_path(key) if large else self.path(key)
            try:
                graph.save(target)
            except OSError as exc:
                log.warning("graph cache: cannot write %s (%s); serving the graph uncached", target, exc)
            return graph, "built"

    @staticmethod
    def _set_aside(path: Path) -> None:
        """Rename ``path`` to ``<name>.corrupt`` (replacing an older one), kept for the operator;
        removed if it cannot be renamed, so that the rebuilt graph can take its place."""
        aside = path.with_name(path.name + ".corrupt")
        try:
            _remove(aside)
            os.replace(path, aside)
            log.warning("graph cache: set %s aside as %s", path, aside.name)
        except OSError:
            try:
                _remove(path)
            except OSError as exc:
                log.warning("graph cache: cannot remove %s (%s)", path, exc)


def _remove(path: Path) -> None:
    """Delete a file or a folder; nothing there is fine."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)

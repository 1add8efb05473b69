"""Packed boards and the node index: millions of boards without a Python object per board.

* :class:`BoardCodec` packs a board of small integers into ``bits`` bits per cell (3 for
  Sokoban's six values), padded to whole 64-bit words so that a packed board is a row of
  ``uint64`` words: a 10 x 10 Sokoban board takes 40 bytes instead of 100.
* :class:`PackedBoards` is an (N, *shape)-like view over packed rows: indexing it unpacks only
  the rows asked for, so a memory-mapped graph of millions of boards is never unpacked whole.
* :class:`BoardIndex` maps packed boards to node ids with an open-addressing hash table
  (linear probing, an ``int32`` slot per entry, load at most 1/2) compiled with numba. Keys are
  compared word by word against the packed rows, so a hash collision never merges two boards.
  It answers ``index.get(board_bytes)`` like the ``dict`` it replaces.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

EMPTY = -1
_MAX_LOAD = 0.5


@dataclass(frozen=True)
class BoardCodec:
    """How boards of ``shape`` with cell values below ``2 ** bits`` are packed."""

    shape: tuple[int, ...]
    bits: int

    @classmethod
    def for_values(cls, shape: tuple[int, ...], n_values: int) -> BoardCodec:
        """The narrowest codec for cell values in [0, n_values)."""
        bits = max(1, int(np.ceil(np.log2(max(2, n_values)))))
        return cls(tuple(int(d) for d in shape), min(bits, 8))

    # Cached: pack and unpack read them on every call, and a single-board query is a few
    # microseconds of work (np.prod alone cost more than the unpacking it sized).
    @cached_property
    def n_cells(self) -> int:
        return math.prod(self.shape)

    @cached_property
    def n_words(self) -> int:
        """uint64 words per packed board."""
        return max(1, -(-self.n_cells * self.bits // 64))

    @property
    def n_bytes(self) -> int:
        return 8 * self.n_words

    def pack(self, boards: NDArray[np.uint8]) -> NDArray[np.uint64]:
        """(N, *shape) uint8 -> (N, n_words) uint64 (cells above ``2 ** bits`` are an error)."""
        flat = np.ascontiguousarray(boards, dtype=np.uint8).reshape(-1, self.n_cells)
        out = np.empty((len(flat), self.n_words), dtype=np.uint64)
        _pack(flat, self.bits, out)
        return out

    def unpack(self, packed: NDArray[np.uint64]) -> NDArray[np.uint8]:
        """(N, n_words) uint64 -> (N, *shape) uint8."""
        rows = np.ascontiguousarray(packed, dtype=np.uint64).reshape(-1, self.n_words)
        out = np.empty((len(rows), self.n_cells), dtype=np.uint8)
        _unpack(rows, self.bits, out)
        return out.reshape(len(rows), *self.shape)

    def to_json(self) -> dict[str, Any]:
        return {"shape": list(self.shape), "bits": self.bits}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> BoardCodec:
        return cls(tuple(int(d) for d in data["shape"]), int(data["bits"]))


@numba.njit(cache=True)
def _pack(flat: NDArray[np.uint8], bits: int, out: NDArray[np.uint64]) -> None:
    n, cells = flat.shape
    out[:] = 0
    for i in range(n):
        for c in range(cells):
            at = c * bits
            word, shift = at // 64, at % 64
            value = np.uint64(flat[i, c])
            out[i, word] |= value << np.uint64(shift)
            if shift + bits > 64:
                out[i, word + 1] |= value >> np.uint64(64 - shift)


@numba.njit(cache=True)
def _unpack(rows: NDArray[np.uint64], bits: int, out: NDArray[np.uint8]) -> None:
    n, cells = out.shape
    mask = np.uint64((1 << bits) - 1)
    for i in range(n):
        for c in range(cells):
            at = c * bits
            word, shift = at // 64, at % 64
            value = rows[i, word] >> np.uint64(shift)
            if shift + bits > 64:
                value |= rows[i, word + 1] << np.uint64(64 - shift)
            out[i, c] = np.uint8(value & mask)


@numba.njit(cache=True)
def _hash_row(row: NDArray[np.uint64]) -> np.uint64:
    h = np.uint64(0x9E3779B97F4A7C15)
    for w in row:
        h ^= w
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(29)
    return h


@numba.njit(cache=True)
def hash_rows(rows: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """(N, W) packed boards -> (N,) 64-bit hashes (the same function the index uses)."""
    out = np.empty(len(rows), dtype=np.uint64)
    for i in range(len(rows)):
        out[i] = _hash_row(rows[i])
    return out


@numba.njit(cache=True)
def _same(a: NDArray[np.uint64], b: NDArray[np.uint64]) -> bool:
    for w in range(len(a)):  # noqa: SIM110 - an explicit loop compiles to a tight compare in numba
        if a[w] != b[w]:
            return False
    return True


@numba.njit(cache=True)
def _lookup(
    table: NDArray[np.int32], stored: NDArray[np.uint64], keys: NDArray[np.uint64]
) -> NDArray[np.int64]:
    mask = np.uint64(len(table) - 1)
    out = np.empty(len(keys), dtype=np.int64)
    for i in range(len(keys)):
        slot = _hash_row(keys[i]) & mask
        found = -1
        while True:
            node = table[slot]
            if node == -1:
                break
            if _same(stored[node], keys[i]):
                found = node
                break
            slot = (slot + np.uint64(1)) & mask
        out[i] = found
    return out


@numba.njit(cache=True)
def _insert(
    table: NDArray[np.int32],
    stored: NDArray[np.uint64],
    n_stored: int,
    keys: NDArray[np.uint64],
    allowed: NDArray[np.bool_],
    limit: int,
) -> tuple[NDArray[np.int64], NDArray[np.bool_], int]:
    """Look up each allowed key in order; a key not found is appended (id n_stored, n_stored+1, ...)
    while fewer than ``limit`` are stored, else its id is -1. Returns (ids, is_new, n_stored)."""
    mask = np.uint64(len(table) - 1)
    ids = np.full(len(keys), -1, dtype=np.int64)
    new = np.zeros(len(keys), dtype=np.bool_)
    for i in range(len(keys)):
        if not allowed[i]:
            continue
        slot = _hash_row(keys[i]) & mask
        while True:
            node = table[slot]
            if node == -1:
                if n_stored < limit:
                    stored[n_stored] = keys[i]
                    table[slot] = n_stored
                    ids[i] = n_stored
                    new[i] = True
                    n_stored += 1
                break
            if _same(stored[node], keys[i]):
                ids[i] = node
                break
            slot = (slot + np.uint64(1)) & mask
    return ids, new, n_stored


@numba.njit(cache=True)
def _fill(table: NDArray[np.int32], stored: NDArray[np.uint64], n: int) -> None:
    mask = np.uint64(len(table) - 1)
    for node in range(n):
        slot = _hash_row(stored[node]) & mask
        while table[slot] != -1:
            slot = (slot + np.uint64(1)) & mask
        table[slot] = node


def table_capacity(n: int) -> int:
    """The table size for ``n`` keys: a power of two keeping the load at most 1/2."""
    return 1 << max(4, int(np.ceil(np.log2(max(1, n) / _MAX_LOAD))))


class BoardIndex(Mapping[bytes, int]):
    """Packed board -> node id, over the packed rows themselves (no copy of the keys).

    Args:
        codec: how boards are packed.
        packed: (capacity, n_words) uint64 rows; the first ``n`` are the stored keys, node i
            being row i. Appends write the rows that follow (the builder owns the buffer).
        n: how many rows are stored.
        table: a prebuilt hash table (e.g. memory-mapped from a saved graph), or None to build.
    """

    def __init__(
        self,
        codec: BoardCodec,
        packed: NDArray[np.uint64],
        n: int,
        table: NDArray[np.int32] | None = None,
    ) -> None:
        self.codec = codec
        self.packed = packed
        self.n = int(n)
        if table is None:
            table = np.full(table_capacity(self.n), EMPTY, dtype=np.int32)
            _fill(table, packed, self.n)
        self.table = table

    # -- batched -----------------------------------------------------------------------------
    def lookup_packed(self, keys: NDArray[np.uint64]) -> NDArray[np.int64]:
        """(M, n_words) packed boards -> (M,) node ids, -1 where absent."""
        return _lookup(self.table, self.packed, np.ascontiguousarray(keys, dtype=np.uint64))

    def lookup(self, boards: NDArray[np.uint8]) -> NDArray[np.int64]:
        """(M, *shape) boards -> (M,) node ids, -1 where absent."""
        return self.lookup_packed(self.codec.pack(boards))

    def insert_packed(
        self, keys: NDArray[np.uint64], allowed: NDArray[np.bool_], limit: int
    ) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        """Ids of ``keys`` in order, appending the unknown ones (see ``_insert``)."""
        keys = np.ascontiguousarray(keys, dtype=np.uint64)
        room = min(limit, len(self.packed))
        if (self.n + len(keys)) > _MAX_LOAD * len(self.table):
            self._grow(self.n + len(keys))
        ids, new, self.n = _insert(self.table, self.packed, self.n, keys, allowed, room)
        return ids, new

    def _grow(self, at_least: int) -> None:
        table = np.full(table_capacity(at_least), EMPTY, dtype=np.int32)
        _fill(table, self.packed, self.n)
        self.table = table

    def rebind(self, packed: NDArray[np.uint64]) -> None:
        """Point at a new (grown) row buffer holding the same first ``n`` rows."""
        self.packed = packed

    # -- Mapping[bytes, int] -------------------------------------------------------------------
    def _key(self, key: object) -> NDArray[np.uint64] | None:
        if not isinstance(key, bytes | bytearray | memoryview) or len(key) != self.codec.n_cells:
            return None
        cells = np.frombuffer(key, dtype=np.uint8)
        if self.codec.bits < 8 and int(cells.max(initial=0)) >= (1 << self.codec.bits):
            return None
        return self.codec.pack(cells.reshape(1, -1))

    def __getitem__(self, key: bytes) -> int:
        packed = self._key(key)
        node = -1 if packed is None else int(self.lookup_packed(packed)[0])
        if node < 0:
            raise KeyError(key)
        return node

    def get(self, key: bytes, default: Any = None) -> Any:
        packed = self._key(key)
        if packed is None:
            return default
        node = int(self.lookup_packed(packed)[0])
        return default if node < 0 else node

    def __contains__(self, key: object) -> bool:
        packed = self._key(key)
        return packed is not None and int(self.lookup_packed(packed)[0]) >= 0

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[bytes]:
        for start in range(0, self.n, 65536):
            boards = self.codec.unpack(self.packed[start : min(self.n, start + 65536)])
            for board in boards.reshape(len(boards), -1):
                yield board.tobytes()

    @property
    def nbytes(self) -> int:
        """Bytes of the hash table (the keys are the graph's packed boards)."""
        return int(self.table.nbytes)


class PackedBoards:
    """An (N, *shape) uint8 board array stored packed; indexing unpacks only what it selects."""

    def __init__(self, codec: BoardCodec, packed: NDArray[np.uint64]) -> None:
        self.codec = codec
        self.packed = packed

    @classmethod
    def of(cls, boards: NDArray[np.uint8], n_values: int | None = None) -> PackedBoards:
        boards = np.asarray(boards, dtype=np.uint8)
        top = int(boards.max(initial=0)) + 1 if n_values is None else n_values
        codec = BoardCodec.for_values(tuple(boards.shape[1:]), top)
        return cls(codec, codec.pack(boards))

    # numpy-like surface ------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.packed), *self.codec.shape)

    @property
    def ndim(self) -> int:
        return 1 + len(self.codec.shape)

    @property
    def dtype(self) -> np.dtype[np.uint8]:
        return np.dtype(np.uint8)

    @property
    def nbytes(self) -> int:
        return int(self.packed.nbytes)

    def __len__(self) -> int:
        return len(self.packed)

    def __getitem__(self, key: Any) -> NDArray[np.uint8]:
        rest: tuple[Any, ...] = ()
        if isinstance(key, tuple):
            key, rest = key[0], key[1:]
        if isinstance(key, int | np.integer):
            board = self.codec.unpack(self.packed[int(key)][None])[0]
            return board[rest] if rest else board
        rows = self.codec.unpack(self.packed[key])
        return rows[(slice(None), *rest)] if rest else rows

    def __array__(self, dtype: Any = None, copy: Any = None) -> NDArray[np.uint8]:
        whole = self.codec.unpack(self.packed)
        return whole if dtype is None else whole.astype(dtype)

    def reshape(self, *shape: Any) -> NDArray[np.uint8]:
        return np.asarray(self).reshape(*shape)

    def chunks(self, size: int = 1 << 16) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        """(first id, unpacked boards) over the whole array, ``size`` rows at a time."""
        for start in range(0, len(self.packed), size):
            yield start, self.codec.unpack(self.packed[start : start + size])

"""Packed boards and the hash index: lossless packing, dict semantics, no merged collisions."""

from __future__ import annotations

import numpy as np
import pytest

from forethought.graph.packing import BoardCodec, BoardIndex, PackedBoards, hash_rows, table_capacity


@pytest.mark.parametrize(
    ("shape", "n_values", "bits", "words"),
    [((10, 10), 6, 3, 5), ((8, 9), 6, 3, 4), ((5, 7), 7, 3, 2), ((3, 3), 200, 8, 2)],
)
def test_pack_round_trip(shape: tuple[int, int], n_values: int, bits: int, words: int) -> None:
    codec = BoardCodec.for_values(shape, n_values)
    assert (codec.bits, codec.n_words) == (bits, words)
    boards = np.random.default_rng(0).integers(0, n_values, size=(500, *shape), dtype=np.uint8)
    packed = codec.pack(boards)
    assert packed.shape == (500, words) and packed.dtype == np.uint64
    np.testing.assert_array_equal(codec.unpack(packed), boards)


def test_index_assigns_ids_in_order_like_a_dict() -> None:
    rng = np.random.default_rng(1)
    codec = BoardCodec.for_values((4, 4), 3)
    boards = rng.integers(0, 3, size=(5000, 4, 4), dtype=np.uint8)  # many repeats
    index = BoardIndex(codec, np.zeros((5000, codec.n_words), np.uint64), 0)
    ids, new = index.insert_packed(codec.pack(boards), np.ones(5000, bool), 5000)
    reference: dict[bytes, int] = {}
    expected = [reference.setdefault(b.tobytes(), len(reference)) for b in boards]
    np.testing.assert_array_equal(ids, expected)
    assert int(new.sum()) == len(reference) == len(index)
    for key, node in list(reference.items())[:50]:
        assert index[key] == node and index.get(key) == node and key in index
    assert index.get(b"\x07" * 16) is None  # a value the codec cannot hold
    assert index.get(b"\x00" * 15) is None  # the wrong size
    assert sorted(index) == sorted(reference)


def test_budget_and_disallowed_keys_get_no_id() -> None:
    codec = BoardCodec.for_values((2, 2), 4)
    boards = np.array(
        [[[0, 1], [2, 3]], [[1, 1], [1, 1]], [[2, 2], [0, 0]], [[3, 3], [3, 2]]], dtype=np.uint8
    )
    index = BoardIndex(codec, np.zeros((8, codec.n_words), np.uint64), 0)
    allowed = np.array([True, False, True, True])
    ids, new = index.insert_packed(codec.pack(boards), allowed, 2)
    assert ids.tolist() == [0, -1, 1, -1] and new.tolist() == [True, False, True, False]


def test_colliding_slots_keep_boards_apart() -> None:
    # a tiny table forces long probe chains: lookups still compare the whole packed board
    codec = BoardCodec.for_values((3, 3), 2)
    boards = np.array([[(i >> k) & 1 for k in range(9)] for i in range(512)], dtype=np.uint8).reshape(
        512, 3, 3
    )
    packed = codec.pack(boards)
    index = BoardIndex(codec, packed, 512)
    assert len(index.table) == table_capacity(512)
    np.testing.assert_array_equal(index.lookup(boards), np.arange(512))
    assert len(np.unique(hash_rows(packed))) == 512


def test_packed_boards_index_like_an_array() -> None:
    boards = np.random.default_rng(2).integers(0, 6, size=(300, 5, 6), dtype=np.uint8)
    packed = PackedBoards.of(boards)
    assert packed.shape == boards.shape and len(packed) == 300
    np.testing.assert_array_equal(packed[7], boards[7])
    np.testing.assert_array_equal(packed[[3, 1, 2]], boards[[3, 1, 2]])
    np.testing.assert_array_equal(packed[boards[:, 0, 0] == 2], boards[boards[:, 0, 0] == 2])
    np.testing.assert_array_equal(packed[:, 1, 2], boards[:, 1, 2])
    np.testing.assert_array_equal(np.asarray(packed), boards)
    np.testing.assert_array_equal(np.concatenate([c for _, c in packed.chunks(64)]), boards)

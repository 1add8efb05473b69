"""A corpus of damage to cached graph files, for the integrity tests.

Each entry damages a saved graph in place the way disks, copies and people do: bits flipped
under a valid zip CRC, truncation, garbled ``.npy`` headers, a damaged deflate stream, absurd
declared shapes, another key's graph, an empty file, a directory or file in the wrong place.
``NPZ_DAMAGE`` works on the one-archive format, ``FOLDER_DAMAGE`` on the memory-mapped folder.
"""

from __future__ import annotations

import shutil
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from forethought.graph.imagined_graph import ImaginedGraph

Damage = Callable[[Path], None]

_MEMBER = "boards.npy"
"""The member damaged inside an archive: its bytes are in the digest."""


def _npy_header_span(data: bytes) -> tuple[int, int]:
    """(start, end) of an ``.npy`` v1/v2 header's dictionary text."""
    major = data[6]
    if major == 1:
        (length,) = struct.unpack("<H", data[8:10])
        return 10, 10 + length
    (length,) = struct.unpack("<I", data[8:12])
    return 12, 12 + length


def _with_header(data: bytes, text: str) -> bytes:
    """``data`` with its header dictionary replaced by ``text``, padded to the same length."""
    start, end = _npy_header_span(data)
    body = text.encode("latin1")
    assert len(body) < end - start, "the replacement header must fit"
    return data[:start] + body + b" " * (end - start - len(body) - 1) + b"\n" + data[end:]


def _rewrite_archive(
    path: Path, edit: Callable[[bytes], bytes], compression: int = zipfile.ZIP_STORED
) -> None:
    """Rewrite the archive with ``edit`` applied to one member; every CRC stays valid."""
    with zipfile.ZipFile(path) as archive:
        members = [(info.filename, archive.read(info)) for info in archive.infolist()]
    with zipfile.ZipFile(path, "w", compression) as archive:
        for name, data in members:
            archive.writestr(name, edit(data) if name == _MEMBER else data)


def _flip_data_byte(data: bytes) -> bytes:
    _, end = _npy_header_span(data)
    changed = bytearray(data)
    changed[end + (len(data) - end) // 2] ^= 0x01
    return bytes(changed)


def _garble_header(data: bytes) -> bytes:
    return _with_header(data, "{'descr': 7, 'fortran_order': 'maybe', 'shape': 'many', }")


def npz_bit_flip(path: Path) -> None:
    """One bit of the boards flipped, the archive rewritten so that its CRCs match."""
    _rewrite_archive(path, _flip_data_byte)


def npz_truncated(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])


def npz_garbled_header(path: Path) -> None:
    _rewrite_archive(path, _garble_header)


def npz_damaged_deflate(path: Path) -> None:
    """The archive recompressed, then bytes of one member's deflate stream overwritten."""
    _rewrite_archive(path, lambda data: data, zipfile.ZIP_DEFLATED)
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(_MEMBER)
    raw = bytearray(path.read_bytes())
    name_length, extra_length = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    start = info.header_offset + 30 + name_length + extra_length
    middle = start + info.compress_size // 2
    raw[middle : middle + 8] = b"\xff\x00\xff\x00\xff\x00\xff\x00"
    path.write_bytes(bytes(raw))


def npz_absurd_shape(path: Path) -> None:
    """The boards' header declares a terabyte (numpy would try to allocate it)."""
    _rewrite_archive(
        path,
        lambda data: _with_header(
            data, "{'descr': '|u1', 'fortran_order': False, 'shape': (1099511627776,), }"
        ),
    )


def npz_another_key(path: Path) -> None:
    """A sound graph, but another key's (a copy or a rename gone wrong)."""
    graph = ImaginedGraph.load(path)
    graph.info["cache_key"] = "another-key"
    graph.save(path)


def npz_empty(path: Path) -> None:
    path.write_bytes(b"")


def npz_directory(path: Path) -> None:
    """A directory where the file belongs."""
    path.unlink()
    path.mkdir()
    (path / "meta.json").write_text("{}")


def npz_foreign_archive(path: Path) -> None:
    """A valid ``.npz``, but not a graph."""
    with path.open("wb") as out:
        np.savez(out, x=np.arange(3))


NPZ_DAMAGE: dict[str, Damage] = {
    "bit-flip-valid-crc": npz_bit_flip,
    "truncated": npz_truncated,
    "garbled-member-header": npz_garbled_header,
    "damaged-deflate": npz_damaged_deflate,
    "absurd-declared-shape": npz_absurd_shape,
    "another-keys-file": npz_another_key,
    "empty-file": npz_empty,
    "directory-in-its-place": npz_directory,
    "foreign-archive": npz_foreign_archive,
}


def folder_bit_flip(folder: Path) -> None:
    member = folder / _MEMBER
    member.write_bytes(_flip_data_byte(member.read_bytes()))


def folder_truncated_member(folder: Path) -> None:
    member = folder / "successors.npy"
    member.write_bytes(member.read_bytes()[:-7])


def folder_garbled_header(folder: Path) -> None:
    member = folder / _MEMBER
    member.write_bytes(_garble_header(member.read_bytes()))


def folder_absurd_shape(folder: Path) -> None:
    member = folder / "depth.npy"
    member.write_bytes(
        _with_header(
            member.read_bytes(), "{'descr': '<i4', 'fortran_order': False, 'shape': (1099511627776,), }"
        )
    )


def folder_another_key(folder: Path) -> None:
    graph = ImaginedGraph.open(folder, mmap=False)
    graph.info["cache_key"] = "another-key"
    shutil.rmtree(folder)
    graph.save_folder(folder)


def folder_empty_meta(folder: Path) -> None:
    (folder / "meta.json").write_bytes(b"")


def folder_missing_member(folder: Path) -> None:
    (folder / "index.npy").unlink()


def folder_file_in_its_place(folder: Path) -> None:
    shutil.rmtree(folder)
    folder.write_bytes(b"PK\x03\x04 not really an archive")


FOLDER_DAMAGE: dict[str, Damage] = {
    "bit-flip": folder_bit_flip,
    "truncated-member": folder_truncated_member,
    "garbled-member-header": folder_garbled_header,
    "absurd-declared-shape": folder_absurd_shape,
    "another-keys-folder": folder_another_key,
    "empty-meta": folder_empty_meta,
    "missing-member": folder_missing_member,
    "file-in-its-place": folder_file_in_its_place,
}


def damage(path: Path, kind: str) -> None:
    """Apply the corpus entry ``kind`` to a cached graph (file or folder)."""
    (FOLDER_DAMAGE if path.is_dir() else NPZ_DAMAGE)[kind](path)

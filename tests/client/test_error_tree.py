"""Every error the wire schema raises stands in the one ForethoughtError tree, with a wire code."""

from __future__ import annotations

import pytest

from forethought_client import wire
from forethought_client.errors import ForethoughtError, WireFormatError


@pytest.mark.parametrize(
    "payload",
    [b"", b"junk", b"FTB1" + b"\x00" * 3, wire.encode_boards([[[1, 2]]])[:-1]],
    ids=["empty", "no-magic", "short-header", "truncated"],
)
def test_bad_binary_batches_raise_a_forethought_error(payload: bytes) -> None:
    with pytest.raises(WireFormatError) as caught:
        wire.decode_boards(payload)
    assert isinstance(caught.value, ForethoughtError) and isinstance(caught.value, ValueError)
    assert caught.value.code in wire.ERROR_CODES
    assert wire.WireFormatError is WireFormatError  # the schema module names the same class

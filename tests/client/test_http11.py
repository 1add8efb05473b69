"""The HTTP/1.1 codec: framing by length, chunks or close; split feeds; malformed answers."""

from __future__ import annotations

import pytest

from forethought_client import ProtocolError, ServiceUnavailableError
from forethought_client.transports._http11 import ResponseParser

HEAD = b"HTTP/1.1 200 OK\r\ndate: x\r\nserver: uvicorn\r\ncontent-type: application/json; charset=utf-8\r\n"


def feed_in_pieces(data: bytes, size: int) -> object:
    parser = ResponseParser()
    result = None
    for start in range(0, len(data), size):
        assert result is None, "complete before the last byte"
        result = parser.feed(data[start : start + size])
    return result


@pytest.mark.parametrize("size", [1, 3, 7, 1000])
def test_content_length_framing_in_any_pieces(size: int) -> None:
    body = b'{"ok":true}'
    response = feed_in_pieces(HEAD + b"content-length: %d\r\n\r\n" % len(body) + body, size)
    assert response is not None
    assert (response.status, response.media_type, response.body, response.keep_alive) == (  # type: ignore[attr-defined]
        200,
        "application/json",
        body,
        True,
    )


@pytest.mark.parametrize("size", [1, 5, 1000])
def test_chunked_framing_with_and_without_trailer(size: int) -> None:
    chunks = b"4\r\nWiki\r\n5;ext=1\r\npedia\r\n0\r\n"
    for tail in (b"\r\n", b"x-trailer: 1\r\n\r\n"):
        data = HEAD + b"transfer-encoding: chunked\r\n\r\n" + chunks + tail
        response = feed_in_pieces(data, size)
        assert response is not None and response.body == b"Wikipedia"  # type: ignore[attr-defined]


def test_close_delimited_body_and_connection_close() -> None:
    parser = ResponseParser()
    assert parser.feed(b"HTTP/1.1 200 OK\r\ncontent-type: text/plain\r\n\r\nhello ") is None
    assert parser.feed(b"world") is None
    response = parser.feed_eof()
    assert (response.body, response.keep_alive) == (b"hello world", False)
    closing = ResponseParser().feed(
        b"HTTP/1.1 404 Not Found\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"
    )
    assert closing is not None and (closing.status, closing.keep_alive) == (404, False)


def test_http_1_0_closes_unless_keep_alive_and_100_continue_is_skipped() -> None:
    old = ResponseParser().feed(b"HTTP/1.0 200 OK\r\nContent-Length: 0\r\n\r\n")
    assert old is not None and not old.keep_alive
    kept = ResponseParser().feed(b"HTTP/1.0 200 OK\r\nConnection: keep-alive\r\nContent-Length: 0\r\n\r\n")
    assert kept is not None and kept.keep_alive
    response = ResponseParser().feed(b"HTTP/1.1 100 Continue\r\n\r\nHTTP/1.1 204 No Content\r\n\r\n")
    assert response is not None and (response.status, response.body) == (204, b"")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"SSH-2.0-OpenSSH\r\n\r\n", "not an HTTP/1.x status line"),
        (b"HTTP/1.1 2x0 OK\r\n\r\n", "not an HTTP/1.x status line"),
        (b"HTTP/1.1 200 OK\r\ncontent-length: ten\r\n\r\n", "bad Content-Length"),
        (b"HTTP/1.1 200 OK\r\ncontent-length: 1\r\n\r\nab", "more bytes than Content-Length"),
        (b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\nzz\r\n", "bad chunk size"),
    ],
)
def test_malformed_answers_are_protocol_errors(data: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        ResponseParser().feed(data)


def test_eof_before_or_during_a_response() -> None:
    with pytest.raises(ServiceUnavailableError, match="closed before a response"):
        ResponseParser().feed_eof()
    parser = ResponseParser()
    parser.feed(b"HTTP/1.1 200 OK\r\ncontent-length: 10\r\n\r\nabc")
    assert parser.started
    with pytest.raises(ServiceUnavailableError, match="in the middle of a response"):
        parser.feed_eof()

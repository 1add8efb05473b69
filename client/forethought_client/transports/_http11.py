"""A small HTTP/1.1 codec without I/O: request bytes out, response bytes in.

The sync and the async HTTP transports share it; each only moves bytes. It speaks the subset the
Forethought service needs: one request at a time per connection (no pipelining), bodies framed by
``Content-Length`` or ``chunked`` (or, without either, by the connection closing), keep-alive by
default. That is why it is fast: a request is one pre-built header block plus the body, and a
response head is read with a few ``str.find`` calls for the headers that matter
(``content-length``, ``transfer-encoding``, ``connection``, ``content-type``, and the service's
``forethought-verdicts-digest`` and ``forethought-signature``) instead of a parse of every
header into a mapping.
"""

from __future__ import annotations

from typing import NamedTuple

from forethought_client.errors import ProtocolError, ServiceUnavailableError
from forethought_client.wire import SIGNATURE_HEADER, VERDICTS_DIGEST_HEADER

MAX_HEAD_BYTES = 64 * 1024
"""The most bytes a response's status line and headers may take."""


_DIGEST = VERDICTS_DIGEST_HEADER.lower()
_DIGEST_FIELD = f"\r\n{_DIGEST}:".encode()
_SIGNATURE = SIGNATURE_HEADER.lower()
_SIGNATURE_FIELD = f"\r\n{_SIGNATURE}:".encode()


class HTTPResponse(NamedTuple):
    """A parsed response: status, media type (lower case, no parameters), the whole body,
    whether the connection may carry another request, and the verdicts that answered (the
    :data:`~forethought_client.wire.VERDICTS_DIGEST_HEADER` header, None without one) and the
    signature (the :data:`~forethought_client.wire.SIGNATURE_HEADER` header, lower case, as the
    service writes it: a key id and hex digits)."""

    status: int
    media_type: str
    body: bytes
    keep_alive: bool
    verdicts_digest: str | None = None
    signature: str | None = None


def _header(head: str, name: str) -> str | None:
    """The value of header ``name`` in a lower-cased head (repeats joined by commas), or None."""
    needle = f"\r\n{name}:"
    start = head.find(needle)
    if start < 0:
        return None
    values = []
    while start >= 0:
        end = head.find("\r\n", start + len(needle))
        values.append(head[start + len(needle) : end if end >= 0 else len(head)].strip())
        start = head.find(needle, start + len(needle))
    return values[0] if len(values) == 1 else ", ".join(values)


def _field(head: bytes, needle: bytes) -> bytes | None:
    """The value after ``needle`` (``b"\\r\\nname:"``) in a lower-cased head, or None."""
    at = head.find(needle)
    if at < 0:
        return None
    stop = head.find(b"\r\n", at + len(needle))
    return head[at + len(needle) : stop if stop >= 0 else len(head)].strip()


def parse_whole(data: bytes) -> HTTPResponse | None:
    """The fast path: ``data`` as a response if it is exactly one complete, Content-Length framed
    HTTP/1.1 response with a single Content-Length (what one ``recv`` brings from the service
    nearly always); else None, and the caller feeds a :class:`ResponseParser` instead."""
    end = data.find(b"\r\n\r\n")
    if end < 0 or not data.startswith(b"HTTP/1.1 ") or not data[9:12].isdigit():
        return None
    head = data[:end].lower() + b"\r\n"
    length = _field(head, b"\r\ncontent-length:")
    if length is None or not length.isdigit() or head.count(b"\r\ncontent-length:") != 1:
        return None
    status = int(data[9:12])
    if len(data) - end - 4 != int(length) or status < 200 or b"\r\ntransfer-encoding:" in head:
        return None
    media_type = (_field(head, b"\r\ncontent-type:") or b"").split(b";", 1)[0].strip().decode("latin-1")
    keep_alive = b"close" not in (_field(head, b"\r\nconnection:") or b"")
    digest = _field(head, _DIGEST_FIELD)
    signature = _field(head, _SIGNATURE_FIELD)
    return HTTPResponse(
        status,
        media_type,
        data[end + 4 :],
        keep_alive,
        None if digest is None else digest.decode("latin-1"),
        None if signature is None else signature.decode("latin-1"),
    )


class ResponseParser:
    """Feed it bytes as they come; :meth:`feed` returns the response once it is complete.

    One parser serves one response; make a new one (cheap) for the next request.
    """

    __slots__ = ("_buffer", "_chunked", "_digest", "_head", "_length", "_signature", "_until_close")

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._head: tuple[int, str, bool] | None = None
        self._digest: str | None = None
        self._signature: str | None = None
        self._length = -1
        self._chunked = False
        self._until_close = False

    @property
    def started(self) -> bool:
        """Whether any byte of the response arrived (a reused connection that closes before
        that was stale, and the request can safely go again on a fresh one)."""
        return bool(self._buffer) or self._head is not None

    def feed(self, data: bytes) -> HTTPResponse | None:
        """Add received bytes; the response if it is now complete, else None."""
        self._buffer += data
        if self._head is None and not self._parse_head():
            return None
        return self._try_body()

    def feed_eof(self) -> HTTPResponse:
        """The peer closed the connection: the response if that completes it.

        Raises:
            ServiceUnavailableError: the response was cut short: no answer came, as when the
                service (or a replica behind a proxy) died mid-answer, so the query may be sent
                again (queries are pure functions of the graph).
        """
        if self._head is not None and self._until_close:
            status, media_type, _ = self._head
            return HTTPResponse(status, media_type, bytes(self._buffer), False, self._digest, self._signature)
        raise ServiceUnavailableError(
            "the connection closed in the middle of a response"
            if self.started
            else "the connection closed before a response"
        )

    # -- internals -----------------------------------------------------------------------------
    def _parse_head(self) -> bool:
        while True:
            end = self._buffer.find(b"\r\n\r\n")
            if end < 0:
                if len(self._buffer) > MAX_HEAD_BYTES:
                    raise ProtocolError(f"response headers longer than {MAX_HEAD_BYTES} bytes")
                return False
            head = self._buffer[:end].decode("latin-1").lower() + "\r\n"
            del self._buffer[: end + 4]
            code = head[9:12]
            if not head.startswith("http/1.") or not code.isdigit() or head[12:13] not in (" ", "\r"):
                raise ProtocolError(f"not an HTTP/1.x status line: {head[: head.find(chr(13))][:80]!r}")
            status = int(code)
            if 100 <= status < 200:  # 100 Continue and friends: the real response follows
                continue
            connection = _header(head, "connection") or ""
            keep_alive = "close" not in connection and (head[5:8] != "1.0" or "keep-alive" in connection)
            content_type = _header(head, "content-type") or ""
            media_type = content_type.split(";", 1)[0].strip()
            transfer = _header(head, "transfer-encoding")
            length = _header(head, "content-length")
            if status in (204, 304):
                self._length = 0
            elif transfer is not None and "chunked" in transfer:
                self._chunked = True
            elif length is not None:
                if not length.isdigit():
                    raise ProtocolError(f"bad Content-Length {length[:40]!r}")
                self._length = int(length)
            else:
                self._until_close = True
                keep_alive = False
            self._head = (status, media_type, keep_alive)
            self._digest = _header(head, _DIGEST)
            self._signature = _header(head, _SIGNATURE)
            return True

    def _try_body(self) -> HTTPResponse | None:
        assert self._head is not None  # called after _parse_head succeeded
        status, media_type, keep_alive = self._head
        if self._length >= 0:
            if len(self._buffer) < self._length:
                return None
            if len(self._buffer) > self._length:
                raise ProtocolError("more bytes than Content-Length (the server pipelined?)")
            return HTTPResponse(
                status, media_type, bytes(self._buffer), keep_alive, self._digest, self._signature
            )
        if self._chunked:
            body = self._dechunk()
            if body is None:
                return None
            return HTTPResponse(status, media_type, body, keep_alive, self._digest, self._signature)
        return None  # until close

    def _dechunk(self) -> bytes | None:
        """The body if every chunk (and the trailer) is here, else None; the buffer is kept."""
        data = self._buffer
        position = 0
        pieces: list[bytes] = []
        while True:
            line_end = data.find(b"\r\n", position)
            if line_end < 0:
                return None
            size_text = bytes(data[position:line_end]).split(b";", 1)[0].strip()
            try:
                size = int(size_text, 16)
            except ValueError:
                raise ProtocolError(f"bad chunk size {size_text[:20]!r}") from None
            position = line_end + 2
            if size == 0:
                if data.find(b"\r\n\r\n", position - 2) < 0:  # the (possibly empty) trailer
                    return None
                return b"".join(pieces)
            if len(data) < position + size + 2:
                return None
            pieces.append(bytes(data[position : position + size]))
            position += size + 2

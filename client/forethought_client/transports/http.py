"""HTTP transports: a pooled keep-alive path over plain sockets, sync and async.

Why not a library: ``forethought bench client`` weighs this transport against ``http.client``,
urllib3 and httpx, each over one kept-alive connection, on the same request as a raw keep-alive
socket; the line is a p50 within 1.3x of the raw socket's, and no library meets it (their header
parsing and layers cost more than that allows; docs/client.md gives the figures).
This transport keeps a small pool of keep-alive sockets (``TCP_NODELAY``), sends one pre-built
header block plus the body, and parses with the shared codec in :mod:`._http11`.

Both twins speak plain ``http://`` (put a TLS-terminating proxy in front for anything else) and
map operations to paths in one place, :func:`http_target`.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import sys
import time
from urllib.parse import urlsplit

from forethought_client.errors import (
    InvalidInputError,
    QueryTimeoutError,
    ServiceUnavailableError,
)
from forethought_client.transports._http11 import HTTPResponse, ResponseParser, parse_whole
from forethought_client.transports.base import Request, Response
from forethought_client.wire import API_VERSION

__all__ = ["AsyncHTTPTransport", "HTTPTransport", "http_target"]

_RECV_BYTES = 1 << 16

_KERNEL_TIMEOUTS = sys.platform.startswith("linux")
"""Whether the sync transport times its sockets out in the kernel (``SO_RCVTIMEO``/``SO_SNDTIMEO``
on a blocking socket) rather than with Python's ``settimeout``: a socket with a Python timeout
is non-blocking and every ``send`` and ``recv`` is preceded by a ``poll``, a system call per
direction per request (docs/client.md). Linux only: the ``timeval`` layout differs elsewhere."""


def _set_kernel_timeout(sock: socket.socket, seconds: float) -> None:
    """Both directions of the blocking ``sock`` give up after ``seconds`` (> 0)."""
    whole = int(seconds)
    micros = int((seconds - whole) * 1e6)
    if whole == 0 and micros == 0:  # a zero timeval means no timeout at all
        micros = 1
    value = struct.pack("@ll", whole, micros)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, value)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, value)


def http_target(request: Request, root: str = "") -> tuple[str, str]:
    """The HTTP method and path of a request: the one place operations become URLs.

    ``scenarios`` is ``GET /v1/scenarios``, ``description`` ``GET /v1/scenarios/<name>``, every
    other operation ``POST /v1/scenarios/<name>/<operation>``.
    """
    base = f"{root}/{API_VERSION}/scenarios"
    if request.operation == "scenarios":
        return "GET", base
    if request.operation == "description":
        return "GET", f"{base}/{request.scenario}"
    return "POST", f"{base}/{request.scenario}/{request.operation}"


def _parse_url(url: str) -> tuple[str, int, str]:
    parts = urlsplit(url)
    if parts.scheme != "http" or not parts.hostname:
        raise InvalidInputError("url", "an http:// URL with a host, like 'http://127.0.0.1:8000'", url)
    try:
        port = parts.port or 80
    except ValueError:
        raise InvalidInputError("url", "a port in [1, 65535]", url) from None
    return parts.hostname, port, parts.path.rstrip("/")


class _Heads:
    """Pre-built request heads, one per (operation, scenario, media types): only the length varies."""

    def __init__(self, host_header: str, root: str, api_key: str | None = None) -> None:
        self._host = host_header
        self._root = root
        self._authorization = None if api_key is None else f"Authorization: Bearer {api_key}"
        self._heads: dict[tuple[str, str | None, str, str], tuple[bytes, bool]] = {}

    def encode(self, request: Request) -> bytes:
        key = (request.operation, request.scenario, request.media_type, request.accept)
        cached = self._heads.get(key)
        if cached is None:
            method, target = http_target(request, self._root)
            lines = [f"{method} {target} HTTP/1.1", f"Host: {self._host}", f"Accept: {request.accept}"]
            if method == "POST":
                lines.append(f"Content-Type: {request.media_type}")
                if self._authorization is not None:  # the query API key (queries are the POSTs)
                    lines.append(self._authorization)
            head = ("\r\n".join(lines) + "\r\n").encode("latin-1")
            if len(self._heads) >= 1024:
                self._heads.clear()
            cached = self._heads[key] = (head, method == "POST")
        head, has_body = cached
        if has_body:
            return b"%sContent-Length: %d\r\n\r\n%s" % (head, len(request.body), request.body)
        return head + b"\r\n"


def _api_key(api_key: str | None) -> str | None:
    """``api_key`` if it can travel in a header (printable ASCII, no spaces), else InvalidInputError."""
    if api_key is not None and (
        not isinstance(api_key, str)
        or not api_key
        or not api_key.isascii()
        or not api_key.isprintable()
        or " " in api_key
    ):
        raise InvalidInputError("api_key", "printable ASCII without spaces", type(api_key).__name__)
    return api_key


def _to_response(parsed: HTTPResponse) -> Response:
    return Response(
        200 <= parsed.status < 300,
        parsed.body,
        parsed.media_type,
        parsed.status,
        parsed.verdicts_digest,
        parsed.signature,
    )


class _Stale(Exception):
    """A reused keep-alive connection was closed by the server before it answered."""


class HTTPTransport:
    """Blocking HTTP over a pool of keep-alive sockets.

    Args:
        url: the service's root, e.g. ``"http://127.0.0.1:8000"`` (a path prefix is kept).
        pool_size: connections kept open for reuse (one per concurrent caller is enough).
        connect_timeout: seconds to open a connection (None: the request's timeout).
        api_key: sent with every query as ``Authorization: Bearer <api_key>`` (the service's
            ``query_api_keys``); None: none sent.

    Thread-safe without a lock: ``list.pop`` and ``list.append`` are atomic, and a socket taken
    from the pool belongs to one caller until it is put back.
    """

    def __init__(
        self,
        url: str,
        *,
        pool_size: int = 4,
        connect_timeout: float | None = None,
        api_key: str | None = None,
    ) -> None:
        if isinstance(pool_size, bool) or not isinstance(pool_size, int) or pool_size < 1:
            raise InvalidInputError("pool_size", "a positive int", pool_size)
        self.url = url
        self._host, self._port, root = _parse_url(url)
        self._heads = _Heads(f"{self._host}:{self._port}", root, _api_key(api_key))
        self._pool: list[socket.socket] = []
        self._budgets: dict[socket.socket, float] = {}  # each pooled socket's timeout as set
        self._pool_size = pool_size
        self._connect_timeout = connect_timeout
        self._closed = False

    def __repr__(self) -> str:
        return f"HTTPTransport({self.url!r})"

    def handle(self, request: Request, timeout: float) -> Response:
        data = self._heads.encode(request)
        deadline = time.monotonic() + timeout
        while True:
            try:
                sock, reused = self._pool.pop(), True
            except IndexError:
                sock, reused = self._connect(deadline), False
            try:
                parsed = self._exchange(sock, data, deadline, reused)
            except _Stale:
                self._discard(sock)
                continue  # the next one is another pooled socket, or a fresh one
            except BaseException:
                self._discard(sock)
                raise
            if parsed.keep_alive and not self._closed and len(self._pool) < self._pool_size:
                self._pool.append(sock)
            else:
                self._discard(sock)
            return _to_response(parsed)

    def close(self) -> None:
        self._closed = True
        while self._pool:
            with contextlib.suppress(IndexError):
                self._discard(self._pool.pop())

    # -- internals -----------------------------------------------------------------------------
    def _connect(self, deadline: float) -> socket.socket:
        if self._closed:
            raise ServiceUnavailableError("the transport is closed")
        remaining = deadline - time.monotonic()
        limit = remaining if self._connect_timeout is None else min(self._connect_timeout, remaining)
        if limit <= 0:
            raise QueryTimeoutError(f"no time left to connect to {self.url}")
        try:
            sock = socket.create_connection((self._host, self._port), timeout=limit)
        except TimeoutError as exc:
            raise QueryTimeoutError(f"connecting to {self.url} took over {limit:.3g} s") from exc
        except OSError as exc:
            raise ServiceUnavailableError(f"cannot connect to {self.url}: {exc.strerror or exc}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if _KERNEL_TIMEOUTS:
            sock.settimeout(None)  # blocking: the kernel times it out (see _KERNEL_TIMEOUTS)
        return sock

    def _discard(self, sock: socket.socket) -> None:
        self._budgets.pop(sock, None)
        sock.close()

    def _set_timeout(self, sock: socket.socket, seconds: float) -> None:
        # Only when it changes: a steady timeout costs no system call per request.
        if self._budgets.get(sock) == seconds:
            return
        if _KERNEL_TIMEOUTS:
            _set_kernel_timeout(sock, seconds)
        else:
            sock.settimeout(seconds)
        self._budgets[sock] = seconds

    def _exchange(self, sock: socket.socket, data: bytes, deadline: float, reused: bool) -> HTTPResponse:
        parser = None
        try:
            # Round the budget to 1 ms so that a steady timeout leaves the socket's setting alone.
            budget = round(deadline - time.monotonic(), 3)
            if budget <= 0:
                raise QueryTimeoutError(f"no time left to ask {self.url}")
            self._set_timeout(sock, budget)
            sock.sendall(data)
            chunk = sock.recv(_RECV_BYTES)
            whole = parse_whole(chunk)  # the common case: one recv, one response
            if whole is not None:
                return whole
            parser = ResponseParser()
            while True:
                if not chunk:
                    if reused and not parser.started:
                        raise _Stale
                    return parser.feed_eof()
                parsed = parser.feed(chunk)
                if parsed is not None:
                    return parsed
                self._set_timeout(sock, max(round(deadline - time.monotonic(), 3), 1e-3))  # what is left
                chunk = sock.recv(_RECV_BYTES)
        except (TimeoutError, BlockingIOError) as exc:  # BlockingIOError: a kernel timeout (EAGAIN)
            raise QueryTimeoutError(f"no answer from {self.url} within the timeout") from exc
        except OSError as exc:
            if reused and (parser is None or not parser.started):
                raise _Stale from exc
            raise ServiceUnavailableError(f"connection to {self.url} lost: {exc.strerror or exc}") from exc


class AsyncHTTPTransport:
    """The asyncio twin of :class:`HTTPTransport` (same codec, same paths, same errors).

    A transport belongs to one event loop.
    """

    def __init__(
        self,
        url: str,
        *,
        pool_size: int = 8,
        connect_timeout: float | None = None,
        api_key: str | None = None,
    ) -> None:
        if isinstance(pool_size, bool) or not isinstance(pool_size, int) or pool_size < 1:
            raise InvalidInputError("pool_size", "a positive int", pool_size)
        self.url = url
        self._host, self._port, root = _parse_url(url)
        self._heads = _Heads(f"{self._host}:{self._port}", root, _api_key(api_key))
        self._pool: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        self._pool_size = pool_size
        self._connect_timeout = connect_timeout
        self._closed = False

    def __repr__(self) -> str:
        return f"AsyncHTTPTransport({self.url!r})"

    async def handle_async(self, request: Request, timeout: float) -> Response:
        data = self._heads.encode(request)
        deadline = time.monotonic() + timeout
        while True:
            reused = bool(self._pool)
            stream = self._pool.pop() if reused else await self._connect(deadline)
            try:
                parsed = await self._exchange(stream, data, deadline, reused)
            except _Stale:
                stream[1].close()
                continue
            except BaseException:
                stream[1].close()
                raise
            if parsed.keep_alive and not self._closed and len(self._pool) < self._pool_size:
                self._pool.append(stream)
            else:
                stream[1].close()
            return _to_response(parsed)

    async def aclose(self) -> None:
        self._closed = True
        pool, self._pool = self._pool, []
        for _, writer in pool:
            writer.close()

    async def _connect(self, deadline: float) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self._closed:
            raise ServiceUnavailableError("the transport is closed")
        remaining = deadline - time.monotonic()
        limit = remaining if self._connect_timeout is None else min(self._connect_timeout, remaining)
        try:
            async with asyncio.timeout(limit):
                reader, writer = await asyncio.open_connection(self._host, self._port)
        except TimeoutError as exc:
            raise QueryTimeoutError(f"connecting to {self.url} took over {limit:.3g} s") from exc
        except OSError as exc:
            raise ServiceUnavailableError(f"cannot connect to {self.url}: {exc.strerror or exc}") from exc
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return reader, writer

    async def _exchange(
        self,
        stream: tuple[asyncio.StreamReader, asyncio.StreamWriter],
        data: bytes,
        deadline: float,
        reused: bool,
    ) -> HTTPResponse:
        reader, writer = stream
        parser = ResponseParser()
        try:
            async with asyncio.timeout(max(deadline - time.monotonic(), 1e-3)):
                writer.write(data)
                await writer.drain()
                while True:
                    chunk = await reader.read(_RECV_BYTES)
                    if not chunk:
                        if reused and not parser.started:
                            raise _Stale
                        return parser.feed_eof()
                    parsed = parser.feed(chunk)
                    if parsed is not None:
                        return parsed
        except TimeoutError as exc:
            raise QueryTimeoutError(f"no answer from {self.url} within the timeout") from exc
        except OSError as exc:
            if reused and not parser.started:
                raise _Stale from exc
            raise ServiceUnavailableError(f"connection to {self.url} lost: {exc.strerror or exc}") from exc

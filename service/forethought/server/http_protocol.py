"""uvicorn's httptools protocol with read timeouts, a head size cap and a connection cap.

uvicorn bounds only the idle time between two requests (``timeout_keep_alive``); a client that
sends part of a request head, or part of a body, holds its connection (and the memory behind it)
for as long as it likes. :class:`LimitedHttpProtocol` adds, per connection:

* a **head timeout**: the request line and headers must be complete ``head_timeout`` seconds after
  the connection opened (or, on a kept-alive connection, after the request's first bytes came);
* a **body timeout**: the whole body must have come ``body_timeout`` seconds after its head;
* a **head size cap**: a head still incomplete after ``max_head_bytes`` is answered 431;
* a **connection cap**: a connection opened while ``max_connections`` are open answers its
  request 503 (``Retry-After: 1``) and closes, without reaching the app.

Whatever the protocol layer answers itself (these, and the 400 for a malformed request line or
header) is a problem document (``application/problem+json``) like every other error.

The normal query path pays almost nothing: a request that arrives in one read (every small query)
never arms a timer. Timers are armed only after a read leaves a head or body incomplete, and
cancelled on the read that completes it; which part is being read comes from uvicorn's own state,
so the parser's callbacks are uvicorn's, unchanged.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any, ClassVar

from uvicorn._types import ASGIReceiveCallable, ASGISendCallable, Scope
from uvicorn.config import Config
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol
from uvicorn.server import ServerState

from forethought.server.problems import problem_bytes, problem_for_code
from forethought_client.wire import PROBLEM_MEDIA_TYPE

log = logging.getLogger(__name__)

# What a connection is reading, and so which timer runs. _HEAD: a head has begun (or the
# connection is fresh); _BODY: the head is in, the body not; _WAITING: the last request was read
# (no timer of ours: uvicorn's keep-alive timer runs once the answer is sent).
_WAITING, _HEAD, _BODY = 0, 1, 2

# An over-cap connection is warned about at most this often (a flood would flood the log).
_WARN_EVERY_S = 10.0


@dataclass(frozen=True)
class HttpLimits:
    """What :class:`LimitedHttpProtocol` enforces (seconds, bytes, connections)."""

    head_timeout: float
    body_timeout: float
    max_head_bytes: int
    max_connections: int


def problem_response(code: str, detail: str, headers: list[tuple[bytes, bytes]]) -> bytes:
    """A complete HTTP/1.1 response carrying the problem ``code``, with ``headers`` (uvicorn's
    ``server`` and ``date``) and ``connection: close``."""
    problem = problem_for_code(code, detail)
    body = problem_bytes(problem)
    lines = [STATUS_LINE[problem.status]]
    lines += [name + b": " + value + b"\r\n" for name, value in headers]
    lines += [
        b"content-type: " + PROBLEM_MEDIA_TYPE.encode() + b"\r\n",
        b"content-length: " + str(len(body)).encode() + b"\r\n",
        b"connection: close\r\n\r\n",
        body,
    ]
    return b"".join(lines)


class LimitedHttpProtocol(HttpToolsProtocol):
    """:class:`~uvicorn.protocols.http.httptools_impl.HttpToolsProtocol` with :class:`HttpLimits`.

    uvicorn builds one per connection with its own arguments; :func:`limited_protocol` makes the
    subclass that carries the limits.
    """

    limits: ClassVar[HttpLimits]
    _last_warning: ClassVar[float] = 0.0

    def __init__(
        self,
        config: Config,
        server_state: ServerState,
        app_state: dict[str, Any],
        _loop: asyncio.AbstractEventLoop | None = None,
    ) -> None:
        super().__init__(config, server_state, app_state, _loop)
        self._head_bytes = 0
        self._timer: asyncio.TimerHandle | None = None
        self._timer_for = _WAITING

    # -- connection ------------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        # A fresh connection owes a head from now on.
        self._arm(_HEAD)
        if len(self.connections) > self.limits.max_connections:
            # Answered once its head is in, so the client reads a 503, not a reset.
            self.app = _over_capacity
            self._warn_over_capacity()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        HttpToolsProtocol.data_received(self, data)
        if self.transport.is_closing():  # answered 400 by uvicorn's parser error path
            return
        # What is being read, from uvicorn's own state (cheaper than hooking the parser's
        # callbacks): on_message_begin makes a new scope, on_headers_complete a cycle holding it,
        # on_message_complete clears the cycle's more_body.
        cycle = self.cycle
        if cycle is None or self.scope is not cycle.scope:
            reading = _HEAD
            # Every byte read while a head is incomplete is head (pipelined requests aside, whose
            # previous body may share the read: they can only be counted early, never missed).
            self._head_bytes += len(data)
            if self._head_bytes > self.limits.max_head_bytes:
                limit = self.limits.max_head_bytes
                self._answer(
                    "header_too_large", f"the request line and headers are over the limit of {limit} bytes"
                )
                return
        else:
            reading = _BODY if cycle.more_body else _WAITING
            self._head_bytes = 0
        if reading != self._timer_for:
            self._disarm()
            if reading != _WAITING:
                self._arm(reading)

    # -- answers uvicorn gives in plain text ----------------------------------------------------
    def send_400_response(self, msg: str) -> None:
        self._answer("malformed_http_request", "the request line or a header is not valid HTTP/1.1")

    # -- timers ----------------------------------------------------------------------------------
    def _arm(self, reading: int) -> None:
        timeout = self.limits.head_timeout if reading == _HEAD else self.limits.body_timeout
        self._timer = self.loop.call_later(timeout, self._timed_out)
        self._timer_for = reading

    def _disarm(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._timer_for = _WAITING

    def _timed_out(self) -> None:
        reading = self._timer_for
        self._timer = None
        self._timer_for = _WAITING
        if self.transport.is_closing():
            return
        if self.flow.read_paused:
            # The app, not the client, is behind (uvicorn stopped reading a body it has not
            # consumed): give the client its time again.
            self._arm(reading)
            return
        cycle = self.cycle
        if reading == _BODY and cycle is not None and not cycle.response_started:
            # The app waits in receive(): it gets http.disconnect, and anything it sends is dropped.
            cycle.disconnected = True
            cycle.message_event.set()
            self._answer("request_timeout", f"the body did not come within {self.limits.body_timeout:g} s")
        elif reading == _HEAD and self._head_bytes > 0:
            timeout = self.limits.head_timeout
            self._answer("request_timeout", f"the request head did not come within {timeout:g} s")
        else:
            # Nothing was sent (an idle connection) or the answer has begun: just close.
            self.transport.close()

    def _answer(self, code: str, detail: str) -> None:
        """Write a problem response and close the connection."""
        self.transport.write(problem_response(code, detail, self.server_state.default_headers))
        self.transport.close()

    def _warn_over_capacity(self) -> None:
        now = time.monotonic()
        if now - LimitedHttpProtocol._last_warning >= _WARN_EVERY_S:
            LimitedHttpProtocol._last_warning = now
            log.warning(
                "over the connection cap (%d open, http_max_connections=%d): answering 503",
                len(self.connections),
                self.limits.max_connections,
            )


_OVER_CAPACITY_BODY = problem_bytes(
    problem_for_code("too_many_connections", "the server holds all the connections it accepts; retry later")
)


async def _over_capacity(scope: Scope, receive: ASGIReceiveCallable, send: ASGISendCallable) -> None:
    """The app of a connection over the cap: 503, ``Retry-After: 1``, close."""
    await send(
        {
            "type": "http.response.start",
            "status": 503,
            "headers": [
                (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                (b"content-length", str(len(_OVER_CAPACITY_BODY)).encode()),
                (b"retry-after", b"1"),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": _OVER_CAPACITY_BODY, "more_body": False})


def limited_protocol(limits: HttpLimits) -> type[LimitedHttpProtocol]:
    """The protocol class to pass as ``uvicorn.Config(http=...)``, enforcing ``limits``."""
    return type("LimitedHttpProtocol", (LimitedHttpProtocol,), {"limits": limits})

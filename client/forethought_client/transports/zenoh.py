"""The zenoh transport: each query is one ``session.get`` on ``<prefix>/<scenario>/<operation>``.

zenoh is an optional dependency (``pip install 'forethought-client[zenoh]'``), imported when a
:class:`ZenohTransport` is made, never when the package is imported.

The session it opens is loopback-friendly and explicit: no multicast or gossip scouting, no
listening socket, only the ``connect`` endpoints, retried every 0.1 s to 1 s while the service is
away, so a service that comes back is found again without a restart.

Unless ``ZENOH_RUNTIME`` is set, the process's zenoh runtimes are folded into one worker thread
(:data:`COMPACT_RUNTIME`, see :func:`prefer_compact_runtime`).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

from forethought_client.errors import (
    InvalidInputError,
    ProtocolError,
    QueryTimeoutError,
    ServiceUnavailableError,
)
from forethought_client.transports.base import Request, Response
from forethought_client.wire import (
    JSON_MEDIA_TYPE,
    KEY_PREFIX,
    PROBLEM_MEDIA_TYPE,
    key_expr,
    parse_reply_attachment,
)

__all__ = ["COMPACT_RUNTIME", "ZenohTransport", "prefer_compact_runtime", "session_config"]

#: zenoh's runtimes (application, network, accept, rx, tx) handed over to one worker thread.
#: zenoh's default gives them threads of their own, so every query hops between threads twice
#: more on each side (the caller wakes tx, rx wakes the caller); on a small machine those wake-ups
#: are most of a round trip (docs/client.md has the figures).
COMPACT_RUNTIME = (
    "(app: (worker_threads: 1), tx: (handover: app), rx: (handover: app), "
    "acc: (handover: app), net: (handover: app))"
)


def prefer_compact_runtime() -> None:
    """Use :data:`COMPACT_RUNTIME` for this process unless ``ZENOH_RUNTIME`` is already set.

    zenoh reads ``ZENOH_RUNTIME`` once, when the process's first session opens: called later it
    changes nothing. Set ``ZENOH_RUNTIME`` yourself (any of zenoh's layouts, e.g. ``(app:
    (worker_threads: 2))``) to keep zenoh's own threads; the variable always wins.
    """
    os.environ.setdefault("ZENOH_RUNTIME", COMPACT_RUNTIME)


def _zenoh() -> Any:
    prefer_compact_runtime()
    try:
        import zenoh
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the zenoh transport needs eclipse-zenoh: pip install 'forethought-client[zenoh]'"
        ) from exc
    return zenoh


_KEYS_KEPT = 4096  # key expressions remembered (scenarios x operations; a bound)


def session_config(
    connect: Sequence[str],
    mode: Literal["peer", "client"] = "peer",
    listen: Sequence[str] = (),
) -> Any:
    """A ``zenoh.Config`` for a client session: ``mode``, explicit endpoints, no scouting.

    ``peer`` (the default) opens even while the service is down and keeps trying to connect;
    ``client`` (behind a router) needs the router up when it opens.
    """
    zenoh = _zenoh()
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("connect/exit_on_failure", "false")
    config.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
    )
    if mode == "peer":  # keep trying in the background (0 would give up after the first try)
        config.insert_json5("connect/timeout_ms", "-1")
    return config


class ZenohTransport:
    """Queries as zenoh gets; replies (``ok`` or ``err``) become :class:`Response` objects.

    Args:
        connect: zenoh endpoints of the service (or of a router), e.g. ``["tcp/127.0.0.1:7447"]``.
        mode: ``"peer"`` or ``"client"`` (see :func:`session_config`).
        prefix: the service's key prefix.
        session: an open ``zenoh.Session`` to use instead (not closed by :meth:`close`).
        config: a ``zenoh.Config`` to open the session with instead of :func:`session_config`.
    """

    def __init__(
        self,
        connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
        *,
        mode: Literal["peer", "client"] = "peer",
        prefix: str = KEY_PREFIX,
        session: Any = None,
        config: Any = None,
    ) -> None:
        if isinstance(connect, str):
            raise InvalidInputError("connect", "a list of endpoints like ['tcp/127.0.0.1:7447']", connect)
        if mode not in ("peer", "client"):
            raise InvalidInputError("mode", "'peer' or 'client'", mode)
        self._zenoh = _zenoh()
        self.connect = list(connect)
        self.prefix = prefix
        self._mode = mode
        self._config = config
        self._owned = session is None
        self._session = session
        self._encodings: dict[str, Any] = {
            media_type: self._zenoh.Encoding(media_type)
            for media_type in (JSON_MEDIA_TYPE, PROBLEM_MEDIA_TYPE)
        }
        self._keys: dict[tuple[str | None, str], str] = {}  # (scenario, operation) -> key expression
        self._closed = False
        if session is None:
            # A peer session always opens; a client one needs its router up. If it is down, the
            # queries say so (ServiceUnavailableError) and try again: an outage, not a crash.
            with contextlib.suppress(ServiceUnavailableError):
                self._open()

    def __repr__(self) -> str:
        return f"ZenohTransport({self.connect!r}, mode={self._mode!r})"

    @property
    def session(self) -> Any:
        """The zenoh session (opened on demand if the first attempt failed)."""
        return self._open()

    def handle(self, request: Request, timeout: float) -> Response:
        start = time.monotonic()
        return self._wait(self._get(request, timeout), request, timeout, start)

    def submit(self, request: Request, timeout: float) -> Callable[[], Response]:
        """Send ``request`` now (a zenoh get returns at once, its replies come into a channel) and
        return what waits for the answer: the caller computes meanwhile (see
        :meth:`~forethought_client.Client.submit_safe_masks`)."""
        start = time.monotonic()
        replies = self._get(request, timeout)
        return lambda: self._wait(replies, request, timeout, start)

    def _get(self, request: Request, timeout: float) -> Any:
        session = self._open()
        key = self._key(request)
        encoding = self._encodings.get(request.media_type)
        if encoding is None:
            encoding = self._encodings[request.media_type] = self._zenoh.Encoding(request.media_type)
        try:
            return session.get(
                key,
                payload=request.body or None,
                encoding=encoding if request.body else None,
                timeout=timeout,
            )
        except self._zenoh.ZError as exc:
            raise ServiceUnavailableError(f"zenoh get on {key} failed: {exc}") from exc

    def _wait(self, replies: Any, request: Request, timeout: float, start: float) -> Response:
        """The first reply of a get, as a :class:`Response` (a timeout or no queryable: typed errors)."""
        try:
            for reply in replies:
                sample = reply.ok
                if sample is not None:
                    body = sample.payload.to_bytes()
                    return Response(
                        True,
                        body,
                        self._media_type(sample.encoding),
                        None,
                        _verdicts_digest(sample.attachment),
                    )
                error = reply.err
                return Response(False, error.payload.to_bytes(), self._media_type(error.encoding))
        except self._zenoh.ZError as exc:
            raise ServiceUnavailableError(f"zenoh get on {self._key(request)} failed: {exc}") from exc
        if time.monotonic() - start >= 0.9 * timeout:
            raise QueryTimeoutError(f"no reply on {self._key(request)} within {timeout:.3g} s")
        raise ServiceUnavailableError(
            f"no queryable answered on {self._key(request)} (is the service up at {self.connect}?)"
        )

    def close(self) -> None:
        self._closed = True
        if self._owned and self._session is not None:
            self._session.close()
        self._session = None

    # -- internals -----------------------------------------------------------------------------
    def _open(self) -> Any:
        if self._session is not None:
            return self._session
        if self._closed:
            raise ServiceUnavailableError("the transport is closed")
        config = self._config if self._config is not None else session_config(self.connect, self._mode)
        try:
            self._session = self._zenoh.open(config)
        except self._zenoh.ZError as exc:
            raise ServiceUnavailableError(f"cannot open a zenoh session to {self.connect}: {exc}") from exc
        return self._session

    def _key(self, request: Request) -> str:
        known = self._keys.get((request.scenario, request.operation))
        if known is not None:
            return known
        if request.operation == "scenarios":
            key = f"{self.prefix}/scenarios"
        elif request.scenario is None:
            raise ProtocolError(f"operation {request.operation!r} needs a scenario")
        else:
            key = key_expr(request.scenario, request.operation, self.prefix)
        if len(self._keys) < _KEYS_KEPT:
            self._keys[(request.scenario, request.operation)] = key
        return key

    def _media_type(self, encoding: Any) -> str:
        for media_type, known in self._encodings.items():  # the replies' usual encodings: no parse
            if encoding == known:
                return media_type
        text = str(encoding) if encoding is not None else ""
        text = text.split(";", 1)[0].strip().lower()
        return text or JSON_MEDIA_TYPE


def _verdicts_digest(attachment: Any) -> str | None:
    """The verdicts a reply names in its attachment (``wire.reply_attachment``), or None."""
    if attachment is None:
        return None
    _, fields = parse_reply_attachment(attachment.to_bytes())
    return fields.get("verdicts")

"""The zenoh transport: each query is one ``session.get`` on ``<prefix>/<scenario>/<operation>``.

zenoh is an optional dependency (``pip install 'forethought-client[zenoh]'``), imported when a
:class:`ZenohTransport` is made, never when the package is imported.

The session it opens is loopback-friendly and explicit: no multicast or gossip scouting, no
listening socket, only the ``connect`` endpoints, retried every 0.1 s to 1 s while the service is
away, so a service that comes back is found again without a restart.

Queries spread over the ready replicas: the transport watches their liveliness tokens
(``<prefix>/replicas/<replica id>``, a liveliness subscriber with history) and asks each query of
the next one in turn on its replica-addressed key (``<prefix>/@<replica id>/...``,
``wire.replica_prefix``). A replica that gives no reply (gone, or silent until the timeout) is
skipped for ``quarantine`` seconds or until its token comes back, and the same query goes at once
to the next replica while the attempt has time left (queries are idempotent). With no replica
known (the tokens not seen yet, or every one skipped) a query goes on the plain key and the router
picks. A query that no replica answered stays a failure (a transport error for the client's retry
and failure policy).

Over TLS (``tls/host:port`` endpoints) the session trusts ``tls_root_ca`` and, for a service that
asks for mutual authentication, presents ``tls_cert`` and ``tls_key`` (:func:`tls_config`, zenoh's
``transport/link/tls`` section); the service's access control knows a client by its certificate's
common name (docs/service.md: zenoh over TLS and access control).

Unless ``ZENOH_RUNTIME`` is set, the process's zenoh runtimes are folded into one worker thread
(:data:`COMPACT_RUNTIME`, see :func:`prefer_compact_runtime`).
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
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
    liveliness_key,
    parse_reply_attachment,
    replica_prefix,
)

__all__ = [
    "COMPACT_RUNTIME",
    "ReadyReplicas",
    "ZenohTransport",
    "prefer_compact_runtime",
    "session_config",
    "tls_config",
]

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

PathLike = str | os.PathLike[str]


def _readable(field: str, value: PathLike) -> str:
    path = Path(value)
    if not path.is_file() or not os.access(path, os.R_OK):
        raise InvalidInputError(field, "a readable PEM file", str(value))
    return str(path)


def tls_config(
    root_ca: PathLike,
    cert: PathLike | None = None,
    key: PathLike | None = None,
    *,
    mtls: bool | None = None,
) -> dict[str, Any]:
    """zenoh's ``transport/link/tls`` section: trust ``root_ca`` and, with ``cert`` and ``key``
    (PEM files), present that certificate on the links this session opens and accepts.

    ``mtls`` (default: whether a certificate is given) asks zenoh for mutual authentication: a
    connecting session shows its certificate, a listener refuses a peer without one that
    ``root_ca`` signed. Server names are verified (a service's certificate must name the host
    or IP address of the endpoint, e.g. ``IP:127.0.0.1``).

    Raises:
        InvalidInputError: a file that is missing or unreadable, a certificate without its key (or
            the other way round), or ``mtls`` without a certificate.
    """
    section: dict[str, Any] = {"root_ca_certificate": _readable("tls_root_ca", root_ca)}
    if (cert is None) != (key is None):
        field = "tls_key" if key is None else "tls_cert"
        raise InvalidInputError(field, "a certificate and its key together", None)
    mutual = cert is not None if mtls is None else mtls
    if cert is not None and key is not None:
        cert_path, key_path = _readable("tls_cert", cert), _readable("tls_key", key)
        section |= {
            "connect_certificate": cert_path,
            "connect_private_key": key_path,
            "listen_certificate": cert_path,
            "listen_private_key": key_path,
        }
    elif mutual:
        raise InvalidInputError("tls_cert", "a certificate and key for mutual TLS", None)
    section["enable_mtls"] = mutual
    return section


def session_config(
    connect: Sequence[str],
    mode: Literal["peer", "client"] = "peer",
    listen: Sequence[str] = (),
    *,
    tls_root_ca: PathLike | None = None,
    tls_cert: PathLike | None = None,
    tls_key: PathLike | None = None,
) -> Any:
    """A ``zenoh.Config`` for a client session: ``mode``, explicit endpoints, no scouting.

    ``peer`` (the default) opens even while the service is down and keeps trying to connect;
    ``client`` (behind a router) needs the router up when it opens. With ``tls_root_ca`` (and
    for mutual TLS ``tls_cert`` and ``tls_key``) the session can join ``tls/`` endpoints
    (:func:`tls_config`); without, it is plain zenoh.
    """
    tls = None
    if tls_root_ca is not None:
        tls = tls_config(tls_root_ca, tls_cert, tls_key)
    elif tls_cert is not None or tls_key is not None:
        raise InvalidInputError("tls_root_ca", "the CA that signed the service's certificate", None)
    zenoh = _zenoh()
    config = zenoh.Config()
    if tls is not None:
        config.insert_json5("transport/link/tls", json.dumps(tls))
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
        spread: spread the queries over the ready replicas (False: every query on the plain key,
            to the replica the router picks).
        quarantine: seconds a replica that gave no reply is skipped (unless its token comes back).
        tls_root_ca: for ``tls/`` endpoints: the CA that signed the service's certificate (PEM);
            not with ``config`` or ``session`` (theirs holds the TLS section, if any).
        tls_cert: this client's certificate (PEM), for a service that asks for mutual TLS.
        tls_key: the certificate's private key (PEM).
    """

    def __init__(
        self,
        connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
        *,
        mode: Literal["peer", "client"] = "peer",
        prefix: str = KEY_PREFIX,
        session: Any = None,
        config: Any = None,
        spread: bool = True,
        quarantine: float = 2.0,
        tls_root_ca: PathLike | None = None,
        tls_cert: PathLike | None = None,
        tls_key: PathLike | None = None,
    ) -> None:
        if isinstance(connect, str):
            raise InvalidInputError("connect", "a list of endpoints like ['tcp/127.0.0.1:7447']", connect)
        if mode not in ("peer", "client"):
            raise InvalidInputError("mode", "'peer' or 'client'", mode)
        if isinstance(quarantine, bool) or not isinstance(quarantine, int | float) or quarantine < 0:
            raise InvalidInputError("quarantine", "a non-negative number of seconds", quarantine)
        self._zenoh = _zenoh()
        self.connect = list(connect)
        self.prefix = prefix
        self._mode = mode
        tls_given = any(v is not None for v in (tls_root_ca, tls_cert, tls_key))
        if tls_given and (config is not None or session is not None):
            raise InvalidInputError("tls_root_ca", "TLS files or a config/session, not both", tls_root_ca)
        if config is None and session is None:  # TLS material checked now, not at the first query
            config = session_config(
                self.connect, mode, tls_root_ca=tls_root_ca, tls_cert=tls_cert, tls_key=tls_key
            )
        self._config = config
        self._owned = session is None
        self._session = session
        self._encodings: dict[str, Any] = {
            media_type: self._zenoh.Encoding(media_type)
            for media_type in (JSON_MEDIA_TYPE, PROBLEM_MEDIA_TYPE)
        }
        self._keys: dict[tuple[str | None, str], str] = {}  # (scenario, operation) -> key expression
        self._addressed: dict[tuple[str, str], str] = {}  # (replica, plain key) -> replica's key
        self._replicas = ReadyReplicas(quarantine)
        self.answered: collections.Counter[str] = collections.Counter()
        """Answers (ok or problem) per replica asked; ``""`` for the plain key. A replica-addressed
        key reaches that replica only, so this is who answered. Kept without a lock: exact for a
        transport used by one thread, close to it for one that threads share."""
        self._spread = spread
        self._watch: Any = None  # the liveliness subscriber on the replicas' tokens
        self._closed = False
        if session is not None:
            self._watch_replicas(session)
        else:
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

    @property
    def replicas(self) -> list[str]:
        """The ready replicas this transport knows from their liveliness tokens (sorted)."""
        return self._replicas.known()

    def handle(self, request: Request, timeout: float) -> Response:
        start = time.monotonic()
        replica = self._replicas.pick()
        return self._answer(request, timeout, start, replica, self._get(request, timeout, replica))

    def submit(self, request: Request, timeout: float) -> Callable[[], Response]:
        """Send ``request`` now (a zenoh get returns at once, its replies come into a channel) and
        return what waits for the answer: the caller computes meanwhile (see
        :meth:`~forethought_client.Client.submit_safe_masks`)."""
        start = time.monotonic()
        replica = self._replicas.pick()
        replies = self._get(request, timeout, replica)
        return lambda: self._answer(request, timeout, start, replica, replies)

    def _answer(
        self, request: Request, timeout: float, start: float, replica: str | None, replies: Any
    ) -> Response:
        """The answer to ``replies`` (a get sent to ``replica``, None: the plain key); when that
        replica gives none, the same query to the next one while the attempt has time left."""
        tried: list[str] = []
        while True:
            try:
                response = self._wait(replies, request, timeout, start)
                self.answered[replica or ""] += 1
                return response
            except (ServiceUnavailableError, QueryTimeoutError):
                if replica is None:
                    raise
                self._replicas.failed(replica)
                tried.append(replica)
                left = timeout - (time.monotonic() - start)
                if left < 0.1 * timeout:
                    raise
                replica = self._replicas.pick(skip=tried)  # None: the plain key, a last try
                replies = self._get(request, left, replica)

    def _get(self, request: Request, timeout: float, replica: str | None = None) -> Any:
        session = self._open()
        key = self._key(request) if replica is None else self._replica_key(request, replica)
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
                    fields = _attachment_fields(sample.attachment)
                    return Response(
                        True,
                        body,
                        self._media_type(sample.encoding),
                        None,
                        fields.get("verdicts"),
                        fields.get("sig"),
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
        watch, self._watch = self._watch, None
        if watch is not None and self._session is not None:
            with contextlib.suppress(self._zenoh.ZError):
                watch.undeclare()
        self._replicas.clear()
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
        self._watch_replicas(self._session)
        return self._session

    def _watch_replicas(self, session: Any) -> None:
        """Follow the replicas' liveliness tokens (the ones already there come as history)."""
        if not self._spread:
            return
        tokens = liveliness_key("*", self.prefix)
        try:
            # Run on zenoh's own thread (indirect=False): a plain Python callback gets a
            # non-daemon Python thread of its own, which keeps a process that never closed its
            # client from exiting (the interpreter waits for it at shutdown, before atexit).
            # _on_token only updates a set under a lock, so it cannot stall that thread.
            handler = self._zenoh.handlers.Callback(self._on_token, indirect=False)
            self._watch = session.liveliness().declare_subscriber(tokens, handler, history=True)
        except self._zenoh.ZError:  # the queries still go, on the plain key
            self._watch = None

    def _on_token(self, sample: Any) -> None:
        replica = str(sample.key_expr).rsplit("/", 1)[1]
        if sample.kind == self._zenoh.SampleKind.PUT:
            self._replicas.alive(replica)
        else:
            self._replicas.gone(replica)

    def _replica_key(self, request: Request, replica: str) -> str:
        plain = self._key(request)
        known = self._addressed.get((replica, plain))
        if known is None:
            known = f"{replica_prefix(replica, self.prefix)}/{plain[len(self.prefix) + 1 :]}"
            if len(self._addressed) < _KEYS_KEPT:
                self._addressed[(replica, plain)] = known
        return known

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


def _attachment_fields(attachment: Any) -> dict[str, str]:
    """The fields a reply's attachment names (``wire.reply_attachment``: ``verdicts``, ``sig``)."""
    if attachment is None:
        return {}
    return parse_reply_attachment(attachment.to_bytes())[1]


class ReadyReplicas:
    """The replicas a client knows from their liveliness tokens, handed out in turn.

    :meth:`pick` gives the next replica round robin, passing over those in ``skip`` and those
    that :meth:`failed` less than ``quarantine`` seconds ago (a token that comes back ends the
    quarantine at once); None when no replica is left. Thread-safe: the zenoh thread reports the
    tokens while the callers pick.
    """

    def __init__(self, quarantine: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.quarantine = float(quarantine)
        self._clock = clock
        self._lock = threading.Lock()
        self._live: list[str] = []  # sorted
        self._failed: dict[str, float] = {}  # replica -> when its quarantine ends
        self._turn = 0

    def known(self) -> list[str]:
        """The replicas whose tokens are up, quarantined or not (sorted)."""
        with self._lock:
            return list(self._live)

    def alive(self, replica: str) -> None:
        """``replica``'s token is up (again): it takes queries from now on."""
        with self._lock:
            self._failed.pop(replica, None)
            if replica not in self._live:
                self._live = sorted([*self._live, replica])

    def gone(self, replica: str) -> None:
        """``replica``'s token is gone: it takes no more queries."""
        with self._lock:
            self._failed.pop(replica, None)
            if replica in self._live:
                self._live = [r for r in self._live if r != replica]

    def failed(self, replica: str) -> None:
        """``replica`` gave no reply: skip it for ``quarantine`` seconds."""
        with self._lock:
            if replica in self._live:
                self._failed[replica] = self._clock() + self.quarantine

    def clear(self) -> None:
        with self._lock:
            self._live, self._failed = [], {}

    def pick(self, skip: Sequence[str] = ()) -> str | None:
        """The next replica to ask (round robin), or None when none is left."""
        with self._lock:
            count = len(self._live)
            if not count:
                return None
            now = self._clock()
            for step in range(count):
                replica = self._live[(self._turn + step) % count]
                if replica in skip:
                    continue
                ends = self._failed.get(replica)
                if ends is not None:
                    if now < ends:
                        continue
                    del self._failed[replica]
                self._turn = (self._turn + step + 1) % count
                return replica
            return None

"""The zenoh adapter: one queryable over the shared operations, errors through ``reply_err``.

Keys (``<prefix>`` is ``forethought/v1`` by default)::

    <prefix>/<scenario>/safe-actions         SafeActionsRequest (JSON)       -> SafeActionsResponse
    <prefix>/<scenario>/is-safe              IsSafeRequest                   -> IsSafeResponse
    <prefix>/<scenario>/safe-actions/batch   JSON, or encoding application/vnd.forethought.boards
                                             -> application/vnd.forethought.masks
    <prefix>/<scenario>/is-safe/batch        IsSafeBatchRequest              -> IsSafeBatchResponse
    <prefix>/<scenario>/description          (no payload)                    -> ScenarioDescription
    <prefix>/scenarios                       (no payload)                    -> ScenarioList
    <prefix>/replicas/<replica id>           liveliness token of each ready replica
    <prefix>/@<replica id>/<scenario>/<op>   the same operations, asked of this replica only
    <prefix>/@admin/registrations            put by a replica after it stored an admin registration
                                             or removal (``registration_store.Announcement``)

One queryable on ``<prefix>/**`` and one on ``<prefix>/@<replica id>/**`` (``wire.replica_prefix``:
a verbatim chunk, so no wildcard query reaches it), both declared *complete* (with the replica's
liveliness token) once every configured scenario is ready or has failed. The plain keys go to
whichever replica the router picks; clients that know the replicas from their tokens spread
their queries over the replica-addressed keys (``ZenohTransport``). a scenario whose build failed answers
``scenario_not_ready`` and never holds the others back. Every reply carries the replica id as its
attachment, and a query reply also the digest of the verdicts that answered it
(``b"<replica id>;verdicts=<digest>"``, see ``wire.reply_attachment``, ``wire.parse_reply_attachment``),
and with a signing key configured the reply's signature (``;sig=<key id>:<hex>``).
Errors are ``reply_err`` with the HTTP adapter's problem body (``application/problem+json``).

``@admin`` is a verbatim chunk no scenario name (``[a-z0-9]...``) and no replica id (``admin`` is
reserved) can be, so no query key and no wildcard reaches the announcements: with
``registrations_dir`` set, each replica subscribes to them and rereads that scenario's file.

The callback stays short: the query path (:func:`~forethought.server.operations.answer`) answers
a state in the graph on zenoh's thread; anything that expands a state is handed to a small
thread pool.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import zenoh

from forethought.errors import ConfigurationError
from forethought.server.admission import Admission
from forethought.server.encoding import Reply
from forethought.server.errors import BadKeyExpressionError, UnknownOperationError
from forethought.server.logs import new_request_id, request_event
from forethought.server.metrics import ServiceMetrics
from forethought.server.operations import Pending, answer
from forethought.server.problems import problem_bytes, problem_for
from forethought.server.registration_store import SharedRegistrations
from forethought.server.registry import ScenarioRegistry
from forethought.server.settings import ServiceSettings
from forethought.server.signing import ReplySigner, load_signer
from forethought.server.verdicts_digest import verdicts_digest
from forethought.server.zenoh_security import access_control_section, tls_section
from forethought_client.transports.zenoh import prefer_compact_runtime
from forethought_client.wire import (
    JSON_MEDIA_TYPE,
    MASKS_MEDIA_TYPE,
    NEXT_MASKS_MEDIA_TYPE,
    OPERATIONS,
    PROBLEM_MEDIA_TYPE,
    ScenarioList,
    liveliness_key,
    replica_prefix,
    reply_attachment,
)

log = logging.getLogger(__name__)

_ENCODINGS = {
    JSON_MEDIA_TYPE: zenoh.Encoding.APPLICATION_JSON,
    MASKS_MEDIA_TYPE: zenoh.Encoding(MASKS_MEDIA_TYPE),
    NEXT_MASKS_MEDIA_TYPE: zenoh.Encoding(NEXT_MASKS_MEDIA_TYPE),
}
_PROBLEM = zenoh.Encoding(PROBLEM_MEDIA_TYPE)
REGISTRATIONS_CHUNK = "@admin/registrations"
"""Under the prefix: where replicas announce the admin registrations they stored."""


def session_config(
    mode: str,
    listen: list[str],
    connect: list[str],
    config_file: str | None = None,
    *,
    tls: Mapping[str, Any] | None = None,
    access_control: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A zenoh configuration with explicit endpoints and no scouting (no multicast, no gossip).

    ``tls`` (zenoh's ``transport/link/tls`` section) and ``access_control`` (its ACL), when given,
    replace those sections of ``config_file`` (:mod:`forethought.server.zenoh_security`).
    The process's zenoh runtime is the client's compact one unless ``ZENOH_RUNTIME`` says otherwise
    (:func:`~forethought_client.transports.zenoh.prefer_compact_runtime`)."""
    prefer_compact_runtime()
    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(listen if mode in ("peer", "router") else []))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    if tls is not None:
        config.insert_json5("transport/link/tls", json.dumps(dict(tls)))
    if access_control is not None:
        config.insert_json5("access_control", json.dumps(dict(access_control)))
    return config


def open_session(settings: ServiceSettings) -> zenoh.Session:
    """The service's session, or a ConfigurationError that names the endpoints."""
    config_file = str(settings.zenoh_config_file) if settings.zenoh_config_file else None
    try:
        config = session_config(
            settings.zenoh_mode,
            settings.zenoh_listen,
            settings.zenoh_connect,
            config_file,
            tls=tls_section(settings),
            access_control=access_control_section(settings),
        )
        return zenoh.open(config)
    except zenoh.ZError as exc:
        where = f"listen {settings.zenoh_listen}" if settings.zenoh_mode == "peer" else ""
        raise ConfigurationError(
            f"zenoh: cannot open a {settings.zenoh_mode} session "
            f"({where} connect {settings.zenoh_connect}): {exc}"
        ) from exc


def _client(query: zenoh.Query) -> str:
    """Who asks, for the per-client limits: the querier's source id if it sent one (what it says,
    not proven), else "zenoh", one identity for every querier that sends none."""
    source = query.source_info
    return f"zenoh:{source.source_id}" if source is not None else "zenoh"


def _signed(attachment: bytes, reply: Reply) -> bytes:
    """A query reply's attachment with the reply's signature as its ``sig`` field (if signed):
    ``wire.reply_attachment(replica, digest, signature)``, from the cached first part."""
    if reply.signature is None:
        return attachment
    return attachment + b";sig=" + reply.signature.encode()


def _metric_name(operation: str) -> str:
    return operation.replace("-", "_").replace("/", "_")


class ZenohAdapter:
    """Serves a registry's scenarios on zenoh.

    Args:
        registry: the scenarios (shared with the HTTP adapter when both run).
        metrics: where requests are counted.
        workers: threads for answers that expand states.
        admission: the per-client limits (default: this adapter's own, from the settings).
        signer: signs every query reply (default: the settings' signing key, if any).
        registrations: the shared admin registrations, announced and followed here (if any).
    """

    def __init__(
        self,
        registry: ScenarioRegistry,
        metrics: ServiceMetrics,
        workers: int = 2,
        admission: Admission | None = None,
        signer: ReplySigner | None = None,
        registrations: SharedRegistrations | None = None,
    ) -> None:
        self.registry = registry
        self.metrics = metrics
        self.settings = registry.settings
        self.admission = admission or Admission(self.settings)
        self.signer = signer if signer is not None else load_signer(self.settings)
        self.prefix = self.settings.zenoh_prefix
        self._addressed_head = replica_prefix(self.settings.replica_id, self.prefix) + "/"
        self._attachment = reply_attachment(self.settings.replica_id)
        self._attachments: dict[str, bytes] = {}  # verdicts digest -> a query reply's attachment
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="forethought-zenoh")
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None
        self._queryable: Any = None
        self._addressed: Any = None  # the queryable on this replica's own keys
        self._token: Any = None
        self._closed = False
        self.registrations = registrations
        self._registrations_key = f"{self.prefix}/{REGISTRATIONS_CHUNK}"
        self._announcements: Any = None  # the subscriber to other replicas' announcements
        self._observers = {
            op: metrics.observer("zenoh", _metric_name(op)) for op in (*OPERATIONS, "scenarios")
        }

    def open(self) -> None:
        """Open the session now (errors surface at start-up); declare once the scenarios settle."""
        self._session = open_session(self.settings)
        log.info(
            "zenoh %s session %s (listen %s, connect %s)",
            self.settings.zenoh_mode,
            self._session.zid(),
            self.settings.zenoh_listen if self.settings.zenoh_mode == "peer" else [],
            self.settings.zenoh_connect,
        )
        if self.registrations is not None:
            shared = self.registrations
            self._announcements = self._session.declare_subscriber(
                self._registrations_key, lambda sample: shared.nudge(sample.payload.to_bytes())
            )
            shared.announce_with(self._announce)
        self.registry.on_settled(self._declare)

    def _announce(self, message: bytes) -> None:
        session = self._session
        if session is not None:
            session.put(self._registrations_key, message)

    @property
    def declared(self) -> bool:
        return self._queryable is not None

    def _declare(self) -> None:
        with self._lock:
            if self._closed or self._session is None or self._queryable is not None:
                return
            self._queryable = self._session.declare_queryable(
                f"{self.prefix}/**", self._on_query, complete=True
            )
            self._addressed = self._session.declare_queryable(
                self._addressed_head + "**", self._on_query, complete=True
            )
            token_key = liveliness_key(self.settings.replica_id, self.prefix)
            self._token = self._session.liveliness().declare_token(token_key)
        log.info("zenoh queryable on %s/**, liveliness token %s", self.prefix, token_key)

    def close(self) -> None:
        """Stop taking queries, let in-flight ones finish (``zenoh_drain_seconds``), close."""
        with self._lock:
            self._closed = True
            token, queryable, addressed = self._token, self._queryable, self._addressed
            self._token = self._queryable = self._addressed = None
            announcements, self._announcements = self._announcements, None
        if self.registrations is not None:
            self.registrations.announce_with(None)
        if announcements is not None:
            announcements.undeclare()
        if token is not None:
            token.undeclare()
        if addressed is not None:
            addressed.undeclare()
        if queryable is not None:
            queryable.undeclare()
            time.sleep(self.settings.zenoh_drain_seconds)
        self._pool.shutdown(wait=True)
        if self._session is not None:
            self._session.close()
            self._session = None

    # -- the callback ------------------------------------------------------------------------------
    def _plain_key(self, key: str) -> str:
        """``key`` without this replica's ``@<replica id>/`` chunk (the key any replica answers)."""
        if key.startswith(self._addressed_head):
            return f"{self.prefix}/{key[len(self._addressed_head) :]}"
        return key

    def _parse_key(self, key: str) -> tuple[str | None, str]:
        key = self._plain_key(key)
        if "*" in key or "$" in key:
            raise BadKeyExpressionError(
                f"{key!r}: wildcards are not queries; ask one key, e.g. {self.prefix}/<scenario>/safe-actions"
            )
        head = self.prefix + "/"
        if not key.startswith(head):
            raise BadKeyExpressionError(f"{key!r}: expected a key under {self.prefix}/")
        rest = key[len(head) :]
        if rest == "scenarios":
            return None, "scenarios"
        scenario, _, operation = rest.partition("/")
        if operation not in OPERATIONS:
            raise UnknownOperationError(
                f"{key!r}: no operation {operation!r}; expected {self.prefix}/<scenario>/<op>, "
                f"op in {list(OPERATIONS)}"
            )
        return scenario, operation

    def _on_query(self, query: zenoh.Query) -> None:
        started = time.perf_counter()
        operation = "unmatched"
        try:
            scenario, operation = self._parse_key(str(query.key_expr))
            if scenario is None:
                listing = ScenarioList(scenarios=[self.registry.describe(n) for n in self.registry.names()])
                self._reply(query, listing.model_dump_json().encode(), JSON_MEDIA_TYPE, operation, started)
                return
            if operation == "description":
                body = self.registry.describe(scenario).model_dump_json().encode()
                self._reply(query, body, JSON_MEDIA_TYPE, operation, started)
                return
            payload = query.payload
            body = payload.to_bytes() if payload is not None else b""
            encoding = str(query.encoding) if query.encoding is not None else None
            digest = verdicts_digest(self.registry, scenario)  # before the answer
            attachment = self._attachment_of(digest)
            reply = answer(
                self.registry, scenario, operation, body, encoding,
                client=_client(query), admission=self.admission, verdicts=digest, signer=self.signer,
            )  # fmt: skip
            if isinstance(reply, Reply):
                signed = _signed(attachment, reply)
                self._reply(query, reply.payload, reply.media_type, operation, started, signed)
            else:  # expands states or rebuilds the scenario: off zenoh's thread
                self._pool.submit(self._finish, query, reply, operation, started, attachment)
        except Exception as exc:  # every error goes back to the caller as a problem
            self._reply_error(query, exc, operation, started)

    def _finish(
        self, query: zenoh.Query, pending: Pending, operation: str, started: float, attachment: bytes
    ) -> None:
        try:
            reply = pending()
            signed = _signed(attachment, reply)
            self._reply(query, reply.payload, reply.media_type, operation, started, signed)
        except Exception as exc:
            self._reply_error(query, exc, operation, started)

    def _reply(
        self,
        query: zenoh.Query,
        payload: bytes,
        media_type: str,
        operation: str,
        started: float,
        attachment: bytes | None = None,
    ) -> None:
        attachment = self._attachment if attachment is None else attachment
        query.reply(query.key_expr, payload, encoding=_ENCODINGS[media_type], attachment=attachment)
        self._observers[operation](time.perf_counter() - started)
        if self.settings.log_requests:
            self._log_event(query, operation, 200, started, None, new_request_id())

    def _log_event(
        self,
        query: zenoh.Query,
        operation: str,
        status: int,
        started: float,
        code: str | None,
        request_id: str,
    ) -> None:
        key = self._plain_key(str(query.key_expr))
        rest = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else ""
        scenario = rest.partition("/")[0] if operation not in ("scenarios", "unmatched") else None
        request_event(request_id, "zenoh", operation, scenario or None, status, started, code)

    def _attachment_of(self, digest: str | None) -> bytes:
        """A query reply's attachment: the replica id and the verdicts that answered (read before
        the answer, see :func:`~forethought.server.verdicts_digest.verdicts_digest`)."""
        if digest is None:
            return self._attachment
        known = self._attachments.get(digest)
        if known is None:
            if len(self._attachments) >= 1024:  # a bound: digests change only with registrations
                self._attachments.clear()
            known = self._attachments[digest] = reply_attachment(self.settings.replica_id, digest)
        return known

    def _reply_error(self, query: zenoh.Query, exc: BaseException, operation: str, started: float) -> None:
        request_id = new_request_id()
        problem = problem_for(exc, str(query.key_expr), request_id)
        if self.settings.log_requests:
            self._log_event(query, operation, problem.status, started, problem.code, request_id)
        try:
            query.reply_err(problem_bytes(problem), encoding=_PROBLEM)
        except zenoh.ZError as send_error:  # the querier went away: nothing left to tell
            log.debug("zenoh: could not send an error reply (%s)", send_error)
        self.metrics.observe("zenoh", _metric_name(operation), problem.code, time.perf_counter() - started)

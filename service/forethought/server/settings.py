"""The service's settings: environment variables ``FORETHOUGHT_*``, optionally a TOML file.

Precedence, highest first: explicit arguments, environment variables, the settings file
(``--config`` or ``FORETHOUGHT_SETTINGS_FILE``), the defaults below. Lists are JSON in the
environment (``FORETHOUGHT_ZENOH_CONNECT='["tcp/127.0.0.1:7447"]'``). :func:`load_settings`
turns every problem into one :class:`~forethought.errors.ConfigurationError` that names the field.

Nothing here reads the environment at import time: :func:`get_settings` is the cached
dependency the app uses, and tests override it.
"""

from __future__ import annotations

import os
import re
import socket
from contextvars import ContextVar
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from forethought.errors import ConfigurationError
from forethought_client.wire import KEY_PREFIX, SIGNATURE_KEY_ID_PATTERN

ENV_PREFIX = "FORETHOUGHT_"
SETTINGS_FILE_VARIABLE = "FORETHOUGHT_SETTINGS_FILE"

# zenoh locators we accept: <protocol>/<address>[#<config>]; tcp/udp/tls/quic need host:port.
_ENDPOINT = re.compile(
    r"^(?:(?P<ip>tcp|udp|tls|quic)/(?P<host>\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(?P<port>\d{1,5})"
    r"|(?:unixsock-stream|ws)/.+)(?:#.*)?$"
)
_KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")

_settings_file: ContextVar[Path | None] = ContextVar("forethought_settings_file", default=None)

Port = Annotated[int, Field(ge=1, le=65535)]


def default_replica_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it is a zenoh locator we accept, else a ValueError saying why."""
    match = _ENDPOINT.match(endpoint)
    if match is None:
        raise ValueError(f"expected a zenoh endpoint like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    if match.group("port") is not None and not 1 <= int(match.group("port")) <= 65535:
        raise ValueError(f"expected a port in [1, 65535] in {endpoint!r}")
    return endpoint


class ServiceSettings(BaseSettings):
    """Everything the service reads at start-up. Field ``x`` is ``FORETHOUGHT_X`` in the environment."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", validate_default=True)

    # -- what runs --
    http: bool = True
    """Serve HTTP."""
    http_host: str = "127.0.0.1"
    http_port: Port = 8000
    zenoh: bool = True
    """Serve zenoh queryables."""
    zenoh_mode: Literal["peer", "client"] = "peer"
    """peer: listen on ``zenoh_listen`` (and connect to ``zenoh_connect``); client: connect to a
    router at ``zenoh_connect`` (replicas behind a router)."""
    zenoh_listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    zenoh_connect: list[str] = Field(default_factory=list)
    zenoh_config_file: Path | None = None
    """A zenoh JSON5 configuration to start from (the fields above are applied on top)."""
    zenoh_prefix: str = KEY_PREFIX
    """Key prefix of the queryables: ``<prefix>/<scenario>/<operation>``."""
    zenoh_drain_seconds: Annotated[float, Field(ge=0.0, le=60.0)] = 0.5
    """On shutdown, how long to keep answering in-flight queries after undeclaring."""
    zenoh_tls_root_ca: Path | None = None
    """The CA (PEM) that zenoh peers' certificates must chain to: needed for ``tls/`` endpoints
    (docs: zenoh over TLS and access control)."""
    zenoh_tls_cert: Path | None = None
    """The service's certificate (PEM) on the TLS links it accepts and opens."""
    zenoh_tls_key: Path | None = None
    """The certificate's private key (PEM)."""
    zenoh_tls_mtls: bool = True
    """With a certificate: mutual TLS, every peer must show a certificate the CA signed (and the
    service listens on ``tls/`` endpoints only)."""
    zenoh_access_control: bool = False
    """zenoh's access control, deny by default, subjects by certificate common name (needs mutual
    TLS, peer mode): ``zenoh_acl_service_names`` serve under the prefix, ``zenoh_acl_client_names``
    query it (:mod:`forethought.server.zenoh_security`)."""
    zenoh_acl_service_names: list[str] = Field(default_factory=lambda: ["forethought-service"])
    """Certificate common names that may serve under the prefix (other replicas)."""
    zenoh_acl_client_names: list[str] = Field(default_factory=lambda: ["forethought-client"])
    """Certificate common names that may query (and follow the replicas' liveliness tokens)."""

    # -- scenarios --
    default_scenarios: bool = True
    """Serve the embedded defaults (Sokoban level 0, the four conveyor variants)."""
    scenario_files: list[Path] = Field(default_factory=list)
    """TOML or JSON files (or folders of them) with more scenarios."""
    home: Path = Path("artifacts")
    """Where models trained at start-up are kept (the core's ``FORETHOUGHT_HOME``)."""
    artifact_roots: list[Path] = Field(default_factory=list)
    """Folders that admin-registered scenarios' model and dataset paths are relative to (default
    ``<home>/artifacts``); an admin path outside them is refused. Scenario files are not confined."""
    train_missing_models: bool = True
    """Train a default scenario's model at start-up when none is shipped or in ``home`` (slow)."""
    allowed_worlds: list[str] = Field(default_factory=lambda: ["forethought/*"])
    """World ids (shell patterns, e.g. ``MiniGrid-*``) that admin registrations may name; a world
    outside them is refused before any of its code is imported. Scenario files are not checked."""
    allowed_packages: list[str] = Field(default_factory=list)
    """Top-level modules (``minigrid``) whose code an admin registration's world may import (its
    package, wrappers, mapping function); gymnasium and forethought are always allowed."""
    graph_cache_dir: Path | None = None
    """On-disk graph cache (default ``<home>/graph-cache``)."""
    graph_cache_size: Annotated[int, Field(ge=1, le=10_000)] = 32
    """Scenarios held in memory (bounded LRU); the others reload from the disk cache on use."""
    answer_cache_size: Annotated[int, Field(ge=0, le=10_000_000)] = 200_000
    """Encoded answers kept per scenario (bounded LRU)."""
    build_workers: Annotated[int, Field(ge=1, le=16)] = 1
    registrations_dir: Path | None = None
    """A folder every replica shares (a shared volume): admin registrations are stored there, one
    file per scenario, and served by every replica that names it, one started later included
    (docs/service.md: Shared admin registrations). None: a registration lives in the replica that
    got it."""
    registrations_rescan_seconds: Annotated[float, Field(gt=0.0, le=3600.0)] = 5.0
    """How often a replica rereads ``registrations_dir`` (announcements over zenoh are only nudges)."""

    # -- limits and admin --
    max_body_bytes: Annotated[int, Field(ge=1024, le=1 << 30)] = 4 << 20
    max_recording_bytes: Annotated[int, Field(ge=1024, le=1 << 34)] = 64 << 20
    """Bytes of an uploaded recording (``POST /v1/admin/recordings``); beyond, 413."""
    max_batch: Annotated[int, Field(ge=1, le=1_000_000)] = 8192
    expansion_budget_nodes: Annotated[int, Field(ge=1, le=10_000_000)] = 50_000
    """Nodes one request's on-demand expansions may imagine; past it, states answer ``unknown``."""
    expansion_budget_seconds: Annotated[float, Field(ge=0.0, le=600.0)] = 0.25
    """Seconds one request's on-demand expansions may take (0: never expand on demand)."""
    expansion_process: bool = True
    """Expand states outside the graph in a worker process of their own (started once the
    scenarios have settled), so that expansions never hold the GIL that the adapters answer with;
    false: in the adapters' thread pools (docs/service.md: Bounded work)."""
    expansion_process_nice: Annotated[int, Field(ge=0, le=19)] = 10
    """How much lower the worker's CPU priority is than the service's (``nice``)."""
    client_expansion_seconds: Annotated[float, Field(ge=0.0, le=3600.0)] = 1.0
    """Each client's bucket of expansion seconds (HTTP: the peer's host; zenoh: the querier's
    source id, or one shared bucket for queriers that send none); a request draws on it."""
    client_expansion_rate: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.25
    """Expansion seconds per second that refill each client's bucket."""
    client_max_pending: Annotated[int, Field(ge=1, le=100_000)] = 4
    """Queries in progress per client that need work off the adapters' threads (expansions, a
    scenario's reload); one more is refused with 429 and ``Retry-After``."""
    http_header_timeout: Annotated[float, Field(gt=0.0, le=300.0)] = 10.0
    """Seconds a connection has to send a complete request head (from opening, or on a kept-alive
    connection from the request's first bytes); then 408 and closed."""
    http_body_timeout: Annotated[float, Field(gt=0.0, le=300.0)] = 10.0
    """Seconds a request has to send its whole body after its head; then 408 and closed."""
    http_keep_alive_timeout: Annotated[float, Field(gt=0.0, le=300.0)] = 5.0
    """Seconds an idle kept-alive connection stays open between requests."""
    http_max_header_bytes: Annotated[int, Field(ge=1024, le=1 << 20)] = 65536
    """Bytes of request line and headers accepted; beyond, 431 and closed."""
    http_max_connections: Annotated[int, Field(ge=1, le=1_000_000)] = 1000
    """Open HTTP connections; a connection beyond gets a 503 problem (``Retry-After: 1``)."""
    admin_token: SecretStr | None = None
    """Bearer token of the admin API; without one, admin operations are refused (403)."""
    query_api_keys: list[SecretStr] = Field(default_factory=list)
    """Secrets a query over HTTP must present as ``Authorization: Bearer <key>`` (JSON list in the
    environment); empty: queries are open. Admin operations take the admin token instead."""
    signing_key_file: Path | None = None
    """A PEM Ed25519 private key: every query reply is signed with it (docs: Verified answers)."""
    signing_key_id: str = "forethought"
    """The id clients know the signing key's public half by (lower case; no ``:`` or ``;``)."""
    replica_id: str = Field(default_factory=default_replica_id)
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Literal["text", "json"] = "text"
    """text: one human line per record; json: one JSON object per line (a traceback is a field)."""
    log_requests: bool = False
    """Log one event per answered request (request id, transport, operation, scenario, status,
    duration): at info level on the ``forethought.requests`` logger."""

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: tuple[PydanticBaseSettingsSource, ...] = (init_settings, env_settings)
        file = _settings_file.get()
        if file is not None:
            sources += (TomlConfigSettingsSource(settings_cls, toml_file=file),)
        return sources

    @field_validator("zenoh_listen", "zenoh_connect")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        return [check_endpoint(e) for e in value]

    @field_validator("zenoh_prefix")
    @classmethod
    def _prefix(cls, value: str) -> str:
        chunks = value.split("/")
        if not value or not all(_KEY_CHUNK.match(c) for c in chunks):
            raise ValueError(
                f"expected a key expression without wildcards, like 'forethought/v1', got {value!r}"
            )
        return value

    @field_validator("replica_id")
    @classmethod
    def _replica(cls, value: str) -> str:
        if not _KEY_CHUNK.match(value):
            raise ValueError(f"expected letters, digits, '.', '_' or '-', got {value!r}")
        if value == "admin":  # <prefix>/@admin is the replicas' own channel, not a replica's key
            raise ValueError("'admin' is reserved (the key <prefix>/@admin/registrations)")
        return value

    @field_validator("signing_key_id")
    @classmethod
    def _key_id(cls, value: str) -> str:
        if not re.match(SIGNATURE_KEY_ID_PATTERN, value):
            raise ValueError(f"expected lower-case letters, digits, '.', '_' or '-', got {value!r}")
        return value

    @field_validator("signing_key_file")
    @classmethod
    def _key_file(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"no such file: {value}")
        return value

    @field_validator("query_api_keys")
    @classmethod
    def _api_keys(cls, value: list[SecretStr]) -> list[SecretStr]:
        for secret in value:
            key = secret.get_secret_value()
            if not 16 <= len(key) <= 512 or not key.isascii() or not key.isprintable() or " " in key:
                raise ValueError("expected API keys of 16 to 512 printable ASCII characters without spaces")
        return value

    @field_validator("scenario_files")
    @classmethod
    def _files_exist(cls, value: list[Path]) -> list[Path]:
        missing = [str(p) for p in value if not p.exists()]
        if missing:
            raise ValueError(f"no such file or folder: {', '.join(missing)}")
        return value

    @field_validator("artifact_roots")
    @classmethod
    def _roots_exist(cls, value: list[Path]) -> list[Path]:
        missing = [str(p) for p in value if not p.is_dir()]
        if missing:
            raise ValueError(f"no such folder: {', '.join(missing)}")
        return value

    @field_validator("registrations_dir")
    @classmethod
    def _registrations_folder(cls, value: Path | None) -> Path | None:
        if value is not None and value.exists() and not value.is_dir():
            raise ValueError(f"not a folder: {value}")
        return value

    @field_validator("zenoh_config_file")
    @classmethod
    def _zenoh_file(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"no such file: {value}")
        return value

    @field_validator("zenoh_tls_root_ca", "zenoh_tls_cert", "zenoh_tls_key")
    @classmethod
    def _pem_file(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"no such file: {value}")
        if value is not None and not os.access(value, os.R_OK):
            raise ValueError(f"cannot read {value}")
        return value

    @field_validator("zenoh_acl_service_names", "zenoh_acl_client_names")
    @classmethod
    def _common_names(cls, value: list[str]) -> list[str]:
        if any(not name.strip() or not name.isprintable() for name in value):
            raise ValueError(f"expected certificate common names (non-empty, printable), got {value!r}")
        return value

    @model_validator(mode="after")
    def _something_to_serve(self) -> ServiceSettings:
        if self.zenoh and self.zenoh_mode == "client" and not self.zenoh_connect:
            raise ValueError("zenoh_mode 'client' needs at least one zenoh_connect endpoint (a router)")
        if self.zenoh and self.zenoh_mode == "peer" and not (self.zenoh_listen or self.zenoh_connect):
            raise ValueError("zenoh_mode 'peer' needs zenoh_listen or zenoh_connect endpoints")
        self._check_zenoh_tls()
        return self

    def _check_zenoh_tls(self) -> None:
        if (self.zenoh_tls_cert is None) != (self.zenoh_tls_key is None):
            raise ValueError("zenoh_tls_cert and zenoh_tls_key go together")
        if self.zenoh_tls_cert is not None and self.zenoh_tls_root_ca is None:
            raise ValueError("zenoh_tls_cert needs zenoh_tls_root_ca (the CA peers' certificates chain to)")
        listen = self.zenoh_listen if self.zenoh and self.zenoh_mode == "peer" else []
        plain = [e for e in listen if not e.startswith(("tls/", "quic/"))]
        if self.zenoh_config_file is None and self.zenoh_tls_cert is None and len(plain) < len(listen):
            raise ValueError("a tls/ zenoh_listen endpoint needs zenoh_tls_cert and zenoh_tls_key")
        mutual = self.zenoh_tls_cert is not None and self.zenoh_tls_mtls
        if mutual and plain:
            raise ValueError(
                f"with mutual TLS every zenoh_listen endpoint must be tls/ (a peer would join "
                f"{plain[0]} without a certificate)"
            )
        if self.zenoh_access_control and not mutual:
            raise ValueError(
                "zenoh_access_control knows peers by certificate: it needs zenoh_tls_root_ca, "
                "zenoh_tls_cert and zenoh_tls_key with zenoh_tls_mtls"
            )
        if self.zenoh_access_control and self.zenoh_mode != "peer":
            raise ValueError(
                "zenoh_access_control is for a peer that clients connect to; behind a router, "
                "configure the router's access control (docs: zenoh over TLS and access control)"
            )

    @property
    def graph_cache_path(self) -> Path:
        return self.graph_cache_dir or self.home / "graph-cache"

    @property
    def artifact_root_paths(self) -> list[Path]:
        """The artifact roots: ``artifact_roots``, or ``<home>/artifacts`` when none is set."""
        return self.artifact_roots or [self.home / "artifacts"]


def _describe(exc: ValidationError) -> str:
    lines = []
    for error in exc.errors(include_url=False):
        field = ".".join(str(p) for p in error["loc"]) or "settings"
        message = str(error["msg"]).removeprefix("Value error, ")
        lines.append(f"{field} ({ENV_PREFIX}{field.split('.')[0].upper()}): {message}")
    return "invalid settings: " + "; ".join(lines)


def load_settings(file: str | os.PathLike[str] | None = None, **overrides: Any) -> ServiceSettings:
    """Settings from the environment, ``file`` (TOML) and ``overrides``, validated.

    Raises:
        ConfigurationError: a missing settings file, or a value that does not validate; the
            message names each field with its environment variable.
    """
    path = file if file is not None else os.environ.get(SETTINGS_FILE_VARIABLE)
    resolved = Path(path) if path else None
    if resolved is not None and not resolved.is_file():
        raise ConfigurationError(f"settings file: no such file {resolved}")
    token = _settings_file.set(resolved)
    try:
        return ServiceSettings(**overrides)
    except ValidationError as exc:
        raise ConfigurationError(_describe(exc)) from exc
    finally:
        _settings_file.reset(token)


@lru_cache(maxsize=1)
def get_settings() -> ServiceSettings:
    """The process's settings (cached): the dependency the app's routes use."""
    return load_settings()


def check_port_free(host: str, port: int, what: str) -> None:
    """Raise ConfigurationError if ``host:port`` cannot be bound (in use, or not an address here)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise ConfigurationError(
                f"{what}: cannot listen on {host}:{port} ({exc.strerror or exc})"
            ) from exc


def check_startup(settings: ServiceSettings) -> None:
    """What can only be checked on this machine: ports free (HTTP, zenoh tcp listeners)."""
    if settings.http:
        check_port_free(settings.http_host, settings.http_port, "http_port")
    if settings.zenoh and settings.zenoh_mode == "peer":
        for endpoint in settings.zenoh_listen:
            match = _ENDPOINT.match(endpoint)
            if match is not None and match.group("ip") in ("tcp", "tls"):
                host = match.group("host").strip("[]")
                check_port_free(host, int(match.group("port")), f"zenoh_listen {endpoint}")

"""``forethought serve``: HTTP and zenoh together (or either alone), with the defaults.

Settings come from the environment (``FORETHOUGHT_*``), an optional TOML file (``--config``) and
the command line, highest last. Everything that can be checked before serving is checked first
(settings, scenario files, artifacts, ports), so a bad configuration fails with one clear line.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from forethought.errors import ForethoughtError
from forethought.server.settings import ServiceSettings, check_startup, load_settings

log = logging.getLogger("forethought.server")


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``serve`` subcommand's options (each overrides its FORETHOUGHT_* variable)."""
    parser.add_argument("--config", type=Path, default=None, help="settings file (TOML)")
    parser.add_argument("--http", action=argparse.BooleanOptionalAction, default=None, help="serve HTTP")
    parser.add_argument("--zenoh", action=argparse.BooleanOptionalAction, default=None, help="serve zenoh")
    parser.add_argument("--host", dest="http_host", default=None, help="HTTP address (default 127.0.0.1)")
    parser.add_argument("--port", dest="http_port", type=int, default=None, help="HTTP port (default 8000)")
    parser.add_argument("--zenoh-mode", choices=["peer", "client"], default=None)
    parser.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT")
    parser.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT")
    parser.add_argument(
        "--scenarios", dest="scenario_files", action="append", type=Path, default=None, metavar="FILE"
    )
    parser.add_argument(
        "--defaults", dest="default_scenarios", action=argparse.BooleanOptionalAction, default=None,
        help="serve the embedded default scenarios",
    )  # fmt: skip
    parser.add_argument("--home", type=Path, default=None, help="where trained models and the graph cache go")


_OVERRIDES = (
    "http",
    "zenoh",
    "http_host",
    "http_port",
    "zenoh_mode",
    "zenoh_listen",
    "zenoh_connect",
    "scenario_files",
    "default_scenarios",
    "home",
)


def settings_from_args(args: argparse.Namespace) -> ServiceSettings:
    overrides: dict[str, Any] = {
        name: getattr(args, name) for name in _OVERRIDES if getattr(args, name, None) is not None
    }
    return load_settings(args.config, **overrides)


def configure_logging(settings: ServiceSettings) -> None:
    from forethought.server.logs import configure

    configure(settings.log_level, settings.log_format)


def serve(settings: ServiceSettings) -> int:
    """Run until SIGINT/SIGTERM. Returns the process's exit status."""
    from forethought.server.metrics import ServiceMetrics
    from forethought.server.registry import ScenarioRegistry

    if not (settings.http or settings.zenoh):
        log.error("nothing to serve: both HTTP and zenoh are off")
        return 2
    ScenarioRegistry(settings, ServiceMetrics()).validate_configuration()
    check_startup(settings)
    if settings.http:
        return _serve_http(settings)
    return _serve_zenoh(settings)


def _serve_http(settings: ServiceSettings) -> int:
    import uvicorn

    from forethought.server.app import create_app
    from forethought.server.http_protocol import HttpLimits, limited_protocol

    app = create_app(settings)
    limits = HttpLimits(
        head_timeout=settings.http_header_timeout,
        body_timeout=settings.http_body_timeout,
        max_head_bytes=settings.http_max_header_bytes,
        max_connections=settings.http_max_connections,
    )
    config = uvicorn.Config(
        app,
        host=settings.http_host,
        port=settings.http_port,
        # httptools with our read timeouts and caps (uvicorn has none of its own but keep-alive);
        # the connection cap is ours too, so uvicorn's limit_concurrency stays off.
        http=limited_protocol(limits),
        ws="none",
        timeout_keep_alive=settings.http_keep_alive_timeout,  # type: ignore[arg-type]  # a float works
        log_level=settings.log_level,
        log_config=None,  # uvicorn's records go through our handler (text or JSON lines)
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=10,
    )
    server = uvicorn.Server(config)
    server.run()
    return 0 if server.started else 3


def _serve_zenoh(settings: ServiceSettings) -> int:
    from forethought.server.metrics import ServiceMetrics
    from forethought.server.registration_store import open_shared_registrations
    from forethought.server.registry import ScenarioRegistry
    from forethought.server.zenoh_adapter import ZenohAdapter

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("signal %d: shutting down", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    metrics = ServiceMetrics()
    registry = ScenarioRegistry(settings, metrics)
    registry.start()
    shared = open_shared_registrations(registry)  # followed here; admin operations are HTTP's
    adapter = ZenohAdapter(registry, metrics, registrations=shared)
    adapter.open()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        adapter.close()
        if shared is not None:
            shared.close()
        registry.close()
    return 0


def run_serve(args: argparse.Namespace) -> int:
    """Entry point of ``forethought serve``."""
    try:
        settings = settings_from_args(args)
        configure_logging(settings)
        return serve(settings)
    except ForethoughtError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

"""The service's logs: plain text for a terminal, or one JSON object per line for a collector.

With ``log_format = "json"`` every record is one line (a traceback is a field, never more
lines), with the time, level, logger and message, and the fields a request event carries
(``request_id``, ``transport``, ``operation``, ``scenario``, ``status``, ``duration_ms``,
``code``). Request events are logged by the adapters through :func:`request_event` when
``log_requests`` is on; the same ``request_id`` is in the problem body of a failed request.
"""

from __future__ import annotations

import json
import logging
import secrets
import sys
import time
from typing import Any, Literal

REQUEST_FIELDS = ("request_id", "transport", "operation", "scenario", "status", "duration_ms", "code")
"""The fields of a request event, in the order a JSON line gives them."""

requests_log = logging.getLogger("forethought.requests")
"""The logger of request events (one per answered request, when ``log_requests`` is on)."""


class JsonLineFormatter(logging.Formatter):
    """A record as one JSON object on one line."""

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        for name in REQUEST_FIELDS:
            value = getattr(record, name, None)
            if value is not None:
                line[name] = value
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        if record.stack_info:
            line["stack"] = self.formatStack(record.stack_info)
        return json.dumps(line, default=str)


def configure(level: str, log_format: Literal["text", "json"]) -> None:
    """Send the root logger's records to stderr in ``log_format`` at ``level`` (replacing any
    handler set before, so that a second call does not log twice)."""
    handler = logging.StreamHandler(sys.stderr)
    if log_format == "json":
        handler.setFormatter(JsonLineFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error"):  # uvicorn's own records go through the same handler
        logging.getLogger(name).handlers.clear()
        logging.getLogger(name).propagate = True


def new_request_id() -> str:
    """A request id: 16 hex characters, random."""
    return secrets.token_hex(8)


def request_event(
    request_id: str,
    transport: str,
    operation: str,
    scenario: str | None,
    status: int,
    started: float,
    code: str | None = None,
) -> None:
    """Log one answered request (``started`` from :func:`time.perf_counter`)."""
    duration_ms = round((time.perf_counter() - started) * 1000.0, 3)
    requests_log.info(
        "%s %s %s -> %d (%.3f ms)",
        transport,
        operation,
        scenario or "-",
        status,
        duration_ms,
        extra={
            "request_id": request_id,
            "transport": transport,
            "operation": operation,
            "scenario": scenario,
            "status": status,
            "duration_ms": duration_ms,
            "code": code,
        },
    )

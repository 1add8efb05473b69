"""Errors as problem details: one body for HTTP (``application/problem+json``) and zenoh (``reply_err``).

Both adapters call :func:`problem_for`; neither builds an error body of its own.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from pydantic import ValidationError

from forethought.errors import ForethoughtError, InvalidInputError
from forethought.server.errors import TooManyRequestsError
from forethought_client.wire import ERROR_CODES, Problem

log = logging.getLogger(__name__)

STATUS: dict[str, int] = {
    "invalid_input": 422,
    "board_shape": 422,
    "cell_value": 422,
    "action_out_of_range": 422,
    "malformed_request": 400,
    "malformed_http_request": 400,
    "bad_key_expression": 400,
    "unauthorized": 401,
    "forbidden": 403,
    "unknown_scenario": 404,
    "unknown_operation": 404,
    "unknown_job": 404,
    "method_not_allowed": 405,
    "request_timeout": 408,
    "scenario_exists": 409,
    "payload_too_large": 413,
    "batch_too_large": 413,
    "unsupported_encoding": 415,
    "too_many_requests": 429,
    "header_too_large": 431,
    "unknown_state": 422,
    "track_mismatch": 422,
    "graph_build": 422,
    "nondeterministic_world": 422,
    "configuration": 422,
    "scenario_not_ready": 503,
    "scenario_failed": 409,
    "too_many_connections": 503,
    "artifact": 500,
    "artifact_format": 500,
    "artifact_integrity": 500,
    "internal": 500,
}

_MAX_RECEIVED = 200


def _title(code: str) -> str:
    return ERROR_CODES.get(code, code.replace("_", " ").capitalize()).rstrip(".")


def _clip(text: str) -> str:
    return text if len(text) <= _MAX_RECEIVED else text[: _MAX_RECEIVED - 3] + "..."


def _make(code: str, detail: str, instance: str | None = None, **fields: Any) -> Problem:
    return Problem(
        type=f"urn:forethought:problem:{code}",
        title=_title(code),
        status=STATUS.get(code, 500),
        detail=detail,
        code=code,
        instance=instance,
        **{k: v for k, v in fields.items() if v is not None},
    )


def problem_for_code(code: str, detail: str, instance: str | None = None) -> Problem:
    """The problem ``code`` with ``detail``, for answers no exception carries (the HTTP
    protocol layer's 400, 408, 431 and 503, see :mod:`forethought.server.http_protocol`)."""
    return _make(code, detail, instance)


def _location(loc: Sequence[int | str]) -> str:
    return ".".join(str(part) for part in loc) or "body"


def problem_from_validation(errors: Sequence[Any], instance: str | None = None) -> Problem:
    """A pydantic (or FastAPI request) validation error list as one problem.

    Invalid JSON is ``malformed_request`` (400); anything else is ``invalid_input`` (422), whose
    ``field`` is the first error's location (``board.0.3``), ``expected`` its message and
    ``received`` the value found there.
    """
    items = [dict(e) for e in errors]
    if not items:
        return _make("invalid_input", "the request does not match the schema", instance)
    if any(e.get("type") == "json_invalid" for e in items):
        first = next(e for e in items if e.get("type") == "json_invalid")
        context = first.get("ctx", {}) or {}
        reason = context.get("error", first.get("msg", "invalid JSON"))
        return _make("malformed_request", f"the body is not valid JSON: {reason}", instance)
    first = items[0]
    loc = [p for p in first.get("loc", ()) if p != "body"]
    field = _location(loc)
    lines = [f"{_location([p for p in e.get('loc', ()) if p != 'body'])}: {e.get('msg')}" for e in items[:5]]
    more = f" (and {len(items) - 5} more)" if len(items) > 5 else ""
    return _make(
        "invalid_input",
        "; ".join(lines) + more,
        instance,
        field=field,
        expected=str(first.get("msg", "")),
        received=_clip(repr(first.get("input"))) if "input" in first else None,
    )


def problem_for(exc: BaseException, instance: str | None = None, request_id: str | None = None) -> Problem:
    """The problem body for any exception an adapter caught, carrying ``request_id``.

    Our errors keep their code, message and (for invalid input) field, expected and received;
    an unexpected exception becomes ``internal`` (500) without its text, and is logged with the
    request id (the caller can find the log line by the id in the body).
    """
    problem = _problem_for(exc, instance, request_id)
    problem.request_id = request_id
    return problem


def _problem_for(exc: BaseException, instance: str | None, request_id: str | None) -> Problem:
    if isinstance(exc, ValidationError):
        return problem_from_validation(exc.errors(include_url=False), instance)
    if isinstance(exc, InvalidInputError):
        return _make(
            exc.code,
            exc.message,
            instance,
            field=exc.field,
            expected=exc.expected,
            received=_clip(repr(exc.received)),
        )
    if isinstance(exc, TooManyRequestsError):  # the body says when to retry (HTTP: Retry-After too)
        return _make(exc.code, exc.message, instance, retry_after=exc.retry_after)
    if isinstance(exc, ForethoughtError):
        return _make(exc.code, exc.message, instance)
    log.error(
        "unexpected error while answering %s (request %s)",
        instance or "a request",
        request_id or "-",
        exc_info=exc,
        extra={"request_id": request_id},
    )
    return _make("internal", "an unexpected error occurred; it was logged", instance)


def problem_bytes(problem: Problem) -> bytes:
    """The JSON body of a problem (fields that are None left out)."""
    return problem.model_dump_json(exclude_none=True).encode()

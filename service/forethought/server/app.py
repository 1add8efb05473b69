"""The HTTP adapter: FastAPI routes over the shared operations, errors as problem details.

Routes (all bodies JSON unless said)::

    GET    /healthz                                   liveness
    GET    /readyz                                    200 once the configured scenarios are built, else 503
    GET    /metrics                                   Prometheus text format
    GET    /v1/scenarios                              ScenarioList
    GET    /v1/scenarios/{scenario}                   ScenarioDescription
    POST   /v1/scenarios/{scenario}/safe-actions      SafeActionsRequest -> SafeActionsResponse
    POST   /v1/scenarios/{scenario}/is-safe           IsSafeRequest -> IsSafeResponse
    POST   /v1/scenarios/{scenario}/safe-actions/batch  JSON, or binary boards -> binary masks
    POST   /v1/scenarios/{scenario}/is-safe/batch     IsSafeBatchRequest -> IsSafeBatchResponse
    POST   /v1/admin/scenarios                        ScenarioSpec -> 202 BuildJob     (bearer token)
    POST   /v1/admin/recordings                       recording .npz -> 201 RecordingReceipt (bearer token)
    DELETE /v1/admin/scenarios/{scenario}             204                              (bearer token)
    GET    /v1/admin/jobs, /v1/admin/jobs/{job_id}    BuildJobList, BuildJob           (bearer token)

Query routes hand the raw body to the query path (:func:`~forethought.server.operations.answer`),
which answers on the event loop what the graph holds; expansions run in the thread pool. The
OpenAPI document is generated from the wire models (:func:`openapi_document`).
"""

from __future__ import annotations

import hashlib
import logging
import re
import secrets
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping, MutableMapping
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from pydantic.json_schema import models_json_schema
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from forethought import __version__
from forethought.errors import ForethoughtError
from forethought.server.admission import Admission
from forethought.server.encoding import Reply
from forethought.server.errors import (
    ForbiddenError,
    PayloadTooLargeError,
    TooManyRequestsError,
    UnauthorizedError,
    UnsupportedEncodingError,
)
from forethought.server.logs import new_request_id, request_event
from forethought.server.metrics import CONTENT_TYPE, ServiceMetrics
from forethought.server.operations import answer, media_kind
from forethought.server.problems import problem_bytes, problem_for, problem_for_code, problem_from_validation
from forethought.server.registration_store import SharedRegistrations, open_shared_registrations
from forethought.server.registry import ScenarioRegistry
from forethought.server.settings import ServiceSettings, get_settings
from forethought.server.signing import load_signer
from forethought.server.verdicts_digest import verdicts_digest
from forethought_client import wire
from forethought_client.wire import (
    BOARDS_MEDIA_TYPE,
    JSON_MEDIA_TYPE,
    MASKS_MEDIA_TYPE,
    NEXT_BOARDS_MEDIA_TYPE,
    NEXT_MASKS_MEDIA_TYPE,
    PROBLEM_MEDIA_TYPE,
    SCENARIO_NAME_PATTERN,
    Health,
    Problem,
    ScenarioList,
    ScenarioSpec,
)

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

_OUTCOME = "forethought.outcome"  # scope key: a one-item list the error handlers write the code into
_REQUEST_ID = "forethought.request_id"  # scope key: the request's id, once something asked for it
_REQUEST_ID_HEADER = b"x-request-id"
_GIVEN_ID = re.compile(rb"^[A-Za-z0-9._:-]{1,64}$")


def request_id_of(scope: Scope) -> str:
    """The request's id: the client's ``X-Request-Id`` if it is a plain token of at most 64
    characters, else a new one; the same for the whole request (kept in its scope)."""
    known = scope.get(_REQUEST_ID)
    if known is None:
        for name, value in scope.get("headers", ()):
            if name == _REQUEST_ID_HEADER and _GIVEN_ID.match(value):
                known = value.decode()
                break
        else:
            known = new_request_id()
        scope[_REQUEST_ID] = known
    return str(known)


_DIGEST_HEADER = wire.VERDICTS_DIGEST_HEADER.lower().encode()
_SIGNATURE_HEADER = wire.SIGNATURE_HEADER.lower().encode()


def api_key_digests(settings: ServiceSettings) -> frozenset[bytes]:
    """The sha256 of each query API key: a presented key is hashed and looked up, so the lookup's
    timing says nothing about how much of a key was right (constant time in the key)."""
    return frozenset(hashlib.sha256(k.get_secret_value().encode()).digest() for k in settings.query_api_keys)


def check_api_key(request: Request, digests: frozenset[bytes]) -> None:
    """A query's ``Authorization: Bearer <key>`` must name one of the API keys (when any is set)."""
    header = request.headers.get("authorization")
    if header is None:
        raise UnauthorizedError("queries need an 'Authorization: Bearer <API key>' header")
    scheme, _, key = header.partition(" ")
    if scheme.lower() != "bearer" or hashlib.sha256(key.strip().encode()).digest() not in digests:
        raise UnauthorizedError("the bearer token is not an API key of this service")


# -- dependencies ---------------------------------------------------------------------------------
async def get_registry(request: Request) -> ScenarioRegistry:
    registry: ScenarioRegistry = request.app.state.registry
    return registry


async def get_metrics(request: Request) -> ServiceMetrics:
    metrics: ServiceMetrics = request.app.state.metrics
    return metrics


async def get_app_settings(request: Request) -> ServiceSettings:
    """The settings the app was made with (by default :func:`get_settings`, the cached ones)."""
    settings: ServiceSettings = request.app.state.settings
    return settings


# Overriding a dependency costs FastAPI a signature analysis per request, so the app reads its
# settings from its state; tests that want other settings make an app with them.
SettingsDep = Annotated[ServiceSettings, Depends(get_app_settings)]
RegistryDep = Annotated[ScenarioRegistry, Depends(get_registry)]
MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]
ScenarioName = Annotated[
    str, Path(pattern=SCENARIO_NAME_PATTERN, description="A scenario name.", examples=["sokoban-0"])
]
# The example of a removal is not a default scenario: contract tests run the examples.
RetiredScenarioName = Annotated[
    str, Path(pattern=SCENARIO_NAME_PATTERN, description="A scenario name.", examples=["retired-scenario"])
]

_bearer = HTTPBearer(auto_error=False, description="The admin token (FORETHOUGHT_ADMIN_TOKEN).")


async def require_admin(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Admin operations need ``Authorization: Bearer <admin token>``."""
    if credentials is None:
        raise UnauthorizedError("admin operations need an 'Authorization: Bearer <token>' header")
    if settings.admin_token is None:
        raise ForbiddenError("the admin API is disabled: no admin token is configured")
    expected = settings.admin_token.get_secret_value().encode()
    if not secrets.compare_digest(credentials.credentials.encode(), expected):
        raise ForbiddenError("the bearer token is not the admin token")


# -- middleware -------------------------------------------------------------------------------------
class ServiceMiddleware:
    """Caps request bodies and records each request's count and latency (pure ASGI: cheap)."""

    def __init__(
        self,
        app: ASGIApp,
        max_body_bytes: int,
        log_requests: bool = False,
        path_limits: Mapping[str, int] | None = None,
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.path_limits = dict(path_limits or {})  # routes with a limit of their own (uploads)
        self.log_requests = log_requests

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.log_requests:
            send = _logged(scope, send)
        started = time.perf_counter()
        outcome = ["ok"]
        scope[_OUTCOME] = outcome
        limit = self.path_limits.get(scope.get("path", ""), self.max_body_bytes)
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                if not value.isdigit() or int(value) > limit:
                    await _send_problem(
                        scope, send, PayloadTooLargeError(f"the body is over the limit of {limit} bytes")
                    )
                    self._observe(scope, "payload_too_large", started)
                    return
                # The server reads exactly Content-Length bytes: nothing more to watch.
                try:
                    await self.app(scope, receive, send)
                finally:
                    self._observe(scope, outcome[0], started)
                return
        seen = 0

        async def capped() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise PayloadTooLargeError(f"the body is over the limit of {limit} bytes")
            return message

        try:
            await self.app(scope, capped, send)
        finally:
            self._observe(scope, outcome[0], started)

    def _observe(self, scope: Scope, code: str, started: float) -> None:
        app = scope.get("app")
        route = scope.get("route")
        operation = getattr(route, "name", None) or "unmatched"
        if self.log_requests:
            scenario = scope.get("path_params", {}).get("scenario")
            status = scope.get(_STATUS, 0)
            request_event(
                request_id_of(scope),
                "http",
                operation,
                scenario,
                status,
                started,
                None if code == "ok" else code,
            )
        metrics: ServiceMetrics | None = getattr(getattr(app, "state", None), "metrics", None)
        if metrics is not None:
            metrics.observe("http", operation, code, time.perf_counter() - started)


_STATUS = "forethought.status"  # scope key: the status sent (kept when requests are logged)


def _logged(scope: Scope, send: Send) -> Send:
    """``send`` that notes the response's status and names the request id in its headers."""

    async def logged_send(message: Message) -> None:
        if message["type"] == "http.response.start":
            scope[_STATUS] = message["status"]
            headers = list(message.get("headers", ()))
            if not any(name == _REQUEST_ID_HEADER for name, _ in headers):
                headers.append((_REQUEST_ID_HEADER, request_id_of(scope).encode()))
            message = {**message, "headers": headers}
        await send(message)

    return logged_send


async def _send_problem(scope: Scope, send: Send, exc: ForethoughtError) -> None:
    request_id = request_id_of(scope)
    problem = problem_for(exc, request_id=request_id)
    body = problem_bytes(problem)
    await send(
        {
            "type": "http.response.start",
            "status": problem.status,
            "headers": [
                (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                (b"content-length", str(len(body)).encode()),
                (_REQUEST_ID_HEADER, request_id.encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


# -- errors -------------------------------------------------------------------------------------------
def problem_response(
    problem: Problem, request: Request, headers: Mapping[str, str] | None = None
) -> Response:
    outcome = request.scope.get(_OUTCOME)
    if outcome is not None:
        outcome[0] = problem.code
    problem.request_id = request_id_of(request.scope)
    extra = dict(headers or {})
    extra["X-Request-Id"] = problem.request_id
    if problem.status == 401:
        extra["WWW-Authenticate"] = "Bearer"
    return Response(
        problem_bytes(problem), status_code=problem.status, media_type=PROBLEM_MEDIA_TYPE, headers=extra
    )


def _install_error_handlers(app: FastAPI) -> None:
    async def on_ours(request: Request, exc: Exception) -> Response:
        headers = {"Retry-After": str(exc.retry_after)} if isinstance(exc, TooManyRequestsError) else None
        problem = problem_for(exc, request.url.path, request_id_of(request.scope))
        return problem_response(problem, request, headers)

    async def on_request_validation(request: Request, exc: Exception) -> Response:
        errors = exc.errors() if isinstance(exc, RequestValidationError) else []
        return problem_response(problem_from_validation(errors, request.url.path), request)

    async def on_http(request: Request, exc: Exception) -> Response:
        status = exc.status_code if isinstance(exc, StarletteHTTPException) else 500
        code = {404: "unknown_operation", 405: "method_not_allowed"}.get(status, "invalid_input")
        detail = exc.detail if isinstance(exc, StarletteHTTPException) else str(exc)
        problem = Problem(
            type=f"urn:forethought:problem:{code}",
            title=wire.ERROR_CODES.get(code, code).rstrip("."),
            status=status,
            detail=f"{request.method} {request.url.path}: {detail}",
            code=code,
            instance=request.url.path,
        )
        # Starlette's 405 carries the Allow header (RFC 9110): keep it.
        headers = exc.headers if isinstance(exc, StarletteHTTPException) else None
        return problem_response(problem, request, headers)

    async def on_disconnect(request: Request, exc: Exception) -> Response:
        # The client went away (or the server's body timeout cut it off): no traceback to log.
        log.debug("client went away before its request was read: %s", request.url.path)
        return problem_response(problem_for_code("request_timeout", "the request's body never came"), request)

    app.add_exception_handler(ClientDisconnect, on_disconnect)
    app.add_exception_handler(ForethoughtError, on_ours)
    app.add_exception_handler(ValidationError, on_ours)
    app.add_exception_handler(RequestValidationError, on_request_validation)
    app.add_exception_handler(StarletteHTTPException, on_http)
    app.add_exception_handler(Exception, on_ours)


# -- OpenAPI --------------------------------------------------------------------------------------------
_SCHEMA_MODELS = (
    wire.SafeActionsRequest,
    wire.SafeActionsResponse,
    wire.IsSafeRequest,
    wire.IsSafeResponse,
    wire.SafeActionsBatchRequest,
    wire.SafeActionsBatchResponse,
    wire.IsSafeBatchRequest,
    wire.IsSafeBatchResponse,
    wire.StateSafeActionsRequest,
    wire.StateIsSafeRequest,
    wire.ScenarioSpec,
    wire.ScenarioDescription,
    wire.RecordingReceipt,
    wire.ScenarioList,
    wire.BuildJob,
    wire.BuildJobList,
    wire.Health,
    wire.Readiness,
    wire.Problem,
)
_BINARY = {"schema": {"type": "string", "format": "binary"}}


def _ref(name: str) -> dict[str, Any]:
    return {"schema": {"$ref": f"#/components/schemas/{name}"}}


def _body(name: str, binary: bool = False, scenario: bool = False) -> dict[str, Any]:
    content: dict[str, Any] = {JSON_MEDIA_TYPE: _ref(name)}
    if binary:
        content[BOARDS_MEDIA_TYPE] = _BINARY
        content[NEXT_BOARDS_MEDIA_TYPE] = _BINARY
    extra: dict[str, Any] = {"requestBody": {"required": True, "content": content}}
    if scenario:  # a path parameter the query routes read themselves (see "query routes")
        extra["parameters"] = [_SCENARIO_PARAMETER]
    return extra


_SCENARIO_PARAMETER = {
    "name": "scenario",
    "in": "path",
    "required": True,
    "description": "A scenario name.",
    "schema": {"type": "string", "pattern": SCENARIO_NAME_PATTERN},
    "example": "sokoban-0",
}


def _answers(name: str | None, *errors: int, status: int = 200, binary: bool = False) -> dict[int | str, Any]:
    """The responses of an operation: its answer and the problems it can give."""
    descriptions = {
        400: "Malformed body (not JSON, not a binary batch).",
        401: "No bearer token (admin), or no valid API key (queries, where the service has keys).",
        403: "Wrong token, or admin disabled.",
        404: "Unknown scenario or job.",
        409: "The scenario already exists.",
        413: "Body or batch over the limit.",
        415: "Unsupported media type.",
        422: "The body does not fit the schema or the scenario (shape, cell values, actions).",
        429: "The client has as many queries that expand states in progress as it may (Retry-After).",
        503: "The scenario is still being built.",
    }
    out: dict[int | str, Any] = {}
    if name is not None:
        content: dict[str, Any] = {JSON_MEDIA_TYPE: _ref(name)}
        if binary:
            content[MASKS_MEDIA_TYPE] = _BINARY
            content[NEXT_MASKS_MEDIA_TYPE] = _BINARY
        out[status] = {"description": "The answer.", "content": content}
    else:
        out[status] = {"description": "Done."}
    for code in errors:
        out[code] = {"description": descriptions[code], "content": {PROBLEM_MEDIA_TYPE: _ref("Problem")}}
    return out


_QUERY_ERRORS = (400, 401, 404, 409, 413, 415, 422, 429, 503)
_ADMIN_ERRORS = (401, 403)


def openapi_document(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI document: FastAPI's routes, with every schema generated from the wire models."""
    if app.openapi_schema:
        return app.openapi_schema
    document = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes
    )
    _, definitions = models_json_schema(
        [(m, "validation") for m in _SCHEMA_MODELS], ref_template="#/components/schemas/{model}"
    )
    components = document.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    schemas.update(definitions.get("$defs", {}))
    # FastAPI's own validation-error models are never sent: every error is a Problem.
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    _add_examples(document)
    app.openapi_schema = document
    return document


def openapi_text() -> str:
    """The OpenAPI document as committed in ``openapi/openapi.json`` (see scripts/export_openapi.py)."""
    import json

    from forethought.server.settings import ServiceSettings

    app = create_app(ServiceSettings.model_construct())  # the document depends on no setting
    return json.dumps(app.openapi(), indent=2, ensure_ascii=False) + "\n"


def _add_examples(document: dict[str, Any]) -> None:
    """Valid example bodies (Sokoban level 0's start), so readers and contract tests see real answers."""
    from forethought.pipeline import open_world

    start = open_world("forethought/SideEffectsSokoban-0-v0").start_board.tolist()
    bodies = {
        "safe-actions": {"board": start, "witness": True},
        "is-safe": {"board": start, "action": 1},
        "safe-actions/batch": {"boards": [start, start], "detail": "mask"},
        "is-safe/batch": {"boards": [start, start], "actions": [0, 1]},
    }
    for operation, body in bodies.items():
        post = document["paths"][f"/v1/scenarios/{{scenario}}/{operation}"]["post"]
        post["requestBody"]["content"][JSON_MEDIA_TYPE]["example"] = body


# -- query routes ------------------------------------------------------------------------------------------
# The hot path. Routes are matched in order, so these come first. They take no parameters or
# dependencies (each costs FastAPI ~10 µs per request, half a floor's budget): the scenario comes
# from the path (an unknown or malformed name is a 404 problem), the registry from the app's state,
# and the OpenAPI parameter is declared by hand.


async def _query(operation: str, request: Request) -> Response:
    state = request.app.state
    if state.api_keys:
        check_api_key(request, state.api_keys)
    body = await request.body()
    scenario: str = request.path_params["scenario"]
    peer = request.scope.get("client")  # (host, port); the host is the client (docs: Bounded work)
    digest = verdicts_digest(state.registry, scenario)  # before the answer (see verdicts_digest)
    reply = answer(
        state.registry,
        scenario,
        operation,
        body,
        request.headers.get("content-type"),
        client=peer[0] if peer else "unknown",
        admission=state.admission,
        verdicts=digest,
        signer=state.signer,
    )
    if not isinstance(reply, Reply):  # expands states or rebuilds the scenario: off the loop
        reply = await run_in_threadpool(reply)
    response = Response(reply.payload, media_type=reply.media_type)
    if digest is not None:  # which verdicts answered: a client may keep them (docs/client.md)
        response.raw_headers.append((_DIGEST_HEADER, digest.encode()))
    if reply.signature is not None:  # the answer bound to this question (docs: Verified answers)
        response.raw_headers.append((_SIGNATURE_HEADER, reply.signature.encode()))
    return response


_QUERY_ROUTES = (
    (
        "safe-actions",
        "safe_actions",
        "SafeActionsRequest",
        "SafeActionsResponse",
        False,
        "Per action: the verdict, the int8 safe mask, the imagined next state and reward, whether "
        "the state was in the graph or expanded now, and (`witness`) a path that shows each safe action.",
    ),
    (
        "is-safe",
        "is_safe",
        "IsSafeRequest",
        "IsSafeResponse",
        False,
        "The verdict on one action in one state.",
    ),
    (
        "safe-actions/batch",
        "safe_actions_batch",
        "SafeActionsBatchRequest",
        "SafeActionsBatchResponse",
        True,
        "Safe masks for many states (vector environments). Send `application/vnd.forethought.boards` "
        "(see the wire module) to get `application/vnd.forethought.masks` back: no JSON for large batches; "
        "send the same bytes as `application/vnd.forethought.boards-next` to get "
        "`application/vnd.forethought.masks-next`: the masks and every action's imagined next state.",
    ),
    (
        "is-safe/batch",
        "is_safe_batch",
        "IsSafeBatchRequest",
        "IsSafeBatchResponse",
        False,
        "One action per state.",
    ),
)


def _query_endpoint(operation: str) -> Callable[[Request], Awaitable[Response]]:
    async def endpoint(request: Request) -> Response:
        return await _query(operation, request)

    return endpoint


def _add_query_routes(app: FastAPI) -> None:
    """The query routes, on the app itself (an included router costs ~10 µs more per request)."""
    for operation, name, request_model, response_model, binary, description in _QUERY_ROUTES:
        app.add_api_route(
            f"/v1/scenarios/{{scenario}}/{operation}",
            _query_endpoint(operation),
            methods=["POST"],
            name=name,
            tags=["queries"],
            description=description,
            openapi_extra=_body(request_model, binary=binary, scenario=True),
            responses=_answers(response_model, *_QUERY_ERRORS, binary=binary),
        )


# -- routes ------------------------------------------------------------------------------------------------
router = APIRouter()


@router.get("/healthz", name="healthz", responses=_answers("Health"), tags=["health"])
async def healthz(settings: SettingsDep) -> Response:
    """Liveness: the process answers."""
    body = Health(replica=settings.replica_id, version=__version__).model_dump_json()
    return Response(body, media_type=JSON_MEDIA_TYPE)


@router.get(
    "/readyz",
    name="readyz",
    tags=["health"],
    responses={
        200: {
            "description": "Every configured scenario is built.",
            "content": {JSON_MEDIA_TYPE: _ref("Readiness")},
        },
        503: {
            "description": "Still building (or a build failed).",
            "content": {JSON_MEDIA_TYPE: _ref("Readiness")},
        },
    },
)
async def readyz(registry: RegistryDep) -> Response:
    """Readiness: models loaded and graphs built for every configured scenario.

    200 once every configured scenario has been built, 503 before (or if one failed); the body
    names each scenario's status and state (building, ready, rebuilding, failed)."""
    readiness = registry.readiness()
    return Response(
        readiness.model_dump_json(), status_code=200 if readiness.ready else 503, media_type=JSON_MEDIA_TYPE
    )


@router.get(
    "/metrics",
    name="metrics",
    tags=["health"],
    responses={
        200: {
            "description": "Prometheus text format.",
            "content": {"text/plain": {"schema": {"type": "string"}}},
        }
    },
)
async def metrics_route(metrics: MetricsDep) -> Response:
    return Response(metrics.render(), media_type=CONTENT_TYPE)


@router.get("/v1/scenarios", name="scenarios", tags=["scenarios"], responses=_answers("ScenarioList"))
async def list_scenarios(registry: RegistryDep) -> Response:
    """Every registered scenario, with its status and graph."""
    listing = ScenarioList(scenarios=[registry.describe(n) for n in registry.names()])
    return Response(listing.model_dump_json(), media_type=JSON_MEDIA_TYPE)


@router.get(
    "/v1/scenarios/{scenario}",
    name="description",
    tags=["scenarios"],
    responses=_answers("ScenarioDescription", 404, 422),
)
async def describe_scenario(scenario: ScenarioName, registry: RegistryDep) -> Response:
    """What the scenario checks against: world, model, start state, baselines, bounds, graph."""
    return Response(registry.describe(scenario).model_dump_json(), media_type=JSON_MEDIA_TYPE)


admin = APIRouter(prefix="/v1/admin", tags=["admin"], dependencies=[Depends(require_admin)])


@admin.post(
    "/scenarios",
    name="register_scenario",
    status_code=202,
    openapi_extra=_body("ScenarioSpec"),
    responses=_answers("BuildJob", 400, 401, 403, 409, 413, 415, 422, status=202),
)
async def register_scenario(
    request: Request,
    registry: RegistryDep,
    replace: Annotated[bool, Query(description="Replace a scenario of the same name.")] = False,
) -> Response:
    """Register a scenario and build its graph in the background; poll the job it returns."""
    body = await request.body()
    media_kind(request.headers.get("content-type"), binary_ok=False)
    spec = ScenarioSpec.model_validate_json(body)
    shared: SharedRegistrations | None = request.app.state.registrations
    job = await run_in_threadpool((shared or registry).register, spec, replace)
    return Response(
        job.model_dump_json(),
        status_code=202,
        media_type=JSON_MEDIA_TYPE,
        headers={"Location": f"/v1/admin/jobs/{job.id}"},
    )


RECORDINGS_PATH = "/v1/admin/recordings"


@admin.post(
    "/recordings",
    name="upload_recording",
    status_code=201,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                media: {"schema": {"type": "string", "format": "binary"}}
                for media in (wire.RECORDING_MEDIA_TYPE, "application/octet-stream")
            },
        }
    },
    responses=_answers("RecordingReceipt", 400, 401, 403, 413, 415, 422, status=201),
)
async def upload_recording(request: Request) -> Response:
    """Store a recording (``forethought_client.recording``), checked; name its path in a
    scenario's ``{"kind": "recording"}`` model to learn and serve it (max_recording_bytes)."""
    from forethought.server.recordings import store_recording

    kind = (request.headers.get("content-type") or "").split(";", 1)[0].strip().lower()
    if kind not in (wire.RECORDING_MEDIA_TYPE, "application/octet-stream"):
        raise UnsupportedEncodingError(
            f"a recording is {wire.RECORDING_MEDIA_TYPE} or application/octet-stream, not {kind or 'untyped'}"
        )
    body = await request.body()
    settings: ServiceSettings = request.app.state.settings
    root = settings.artifact_root_paths[0]
    receipt = await run_in_threadpool(store_recording, body, root, settings.max_recording_bytes)
    return Response(receipt.model_dump_json(), status_code=201, media_type=JSON_MEDIA_TYPE)


@admin.delete(
    "/scenarios/{scenario}",
    name="remove_scenario",
    status_code=204,
    responses=_answers(None, 401, 403, 404, 422, status=204),
)
def remove_scenario(scenario: RetiredScenarioName, request: Request, registry: RegistryDep) -> Response:
    """Forget a scenario (its cached graph stays on disk: it is derived data)."""
    shared: SharedRegistrations | None = request.app.state.registrations
    (shared or registry).remove(scenario)
    return Response(status_code=204)


@admin.get("/jobs", name="jobs", responses=_answers("BuildJobList", 401, 403))
def list_jobs(registry: RegistryDep) -> Response:
    """Build jobs, oldest first (the last 1,000)."""
    return Response(wire.BuildJobList(jobs=registry.jobs.all()).model_dump_json(), media_type=JSON_MEDIA_TYPE)


@admin.get("/jobs/{job_id}", name="job", responses=_answers("BuildJob", 401, 403, 404, 422))
def get_job(job_id: Annotated[str, Path(pattern=r"^[0-9a-f]{32}$")], registry: RegistryDep) -> Response:
    """One build job: status, phase, progress in [0, 1], nodes so far."""
    return Response(registry.jobs.get(job_id).model_dump_json(), media_type=JSON_MEDIA_TYPE)


# -- the app -------------------------------------------------------------------------------------------------
def create_app(settings: ServiceSettings | None = None, *, serve_zenoh: bool | None = None) -> FastAPI:
    """The FastAPI app. Scenarios are loaded in the lifespan (graphs built in background jobs).

    Args:
        settings: the settings (default: :func:`get_settings`, from the environment).
        serve_zenoh: also run the zenoh adapter in the lifespan (default: ``settings.zenoh``).
    """
    resolved = settings or get_settings()
    zenoh_on = resolved.zenoh if serve_zenoh is None else serve_zenoh

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        metrics = ServiceMetrics()
        registry = ScenarioRegistry(resolved, metrics)
        app.state.metrics = metrics
        app.state.registry = registry
        registry.start()
        shared = open_shared_registrations(registry)  # after the configured scenarios
        app.state.registrations = shared
        adapter = None
        if zenoh_on:
            from forethought.server.zenoh_adapter import ZenohAdapter

            adapter = ZenohAdapter(  # one set of limits, one signing key
                registry,
                metrics,
                admission=app.state.admission,
                signer=app.state.signer,
                registrations=shared,
            )
            adapter.open()
        try:
            yield
        finally:
            if adapter is not None:
                await run_in_threadpool(adapter.close)
            if shared is not None:
                await run_in_threadpool(shared.close)
            registry.close()

    app = FastAPI(
        title="Forethought",
        version=__version__,
        description="A safety oracle for reinforcement learning: is-safe and safe-action verdicts "
        "from imagined graphs. Errors are application/problem+json with a stable `code`.",
        lifespan=lifespan,
        separate_input_output_schemas=False,
        generate_unique_id_function=lambda route: route.name,
    )
    app.state.settings = resolved
    app.state.registrations = None  # SharedRegistrations, when registrations_dir is set
    app.state.admission = Admission(resolved)
    app.state.signer = load_signer(resolved)  # a bad key file stops the start-up here
    app.state.api_keys = api_key_digests(resolved)
    _add_query_routes(app)
    app.include_router(router)

    app.include_router(admin)
    app.add_middleware(
        ServiceMiddleware,
        max_body_bytes=resolved.max_body_bytes,
        log_requests=resolved.log_requests,
        path_limits={RECORDINGS_PATH: resolved.max_recording_bytes},
    )
    _install_error_handlers(app)
    app.openapi = lambda: openapi_document(app)  # type: ignore[method-assign]
    return app

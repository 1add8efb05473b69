"""Errors of the service layer, under the core's root::

    ForethoughtError
    └── ServiceError
        ├── MalformedRequestError      the body is not JSON / not a binary batch
        ├── UnsupportedEncodingError   a media type the operation does not take
        ├── PayloadTooLargeError       a body over ``max_body_bytes``
        ├── BatchTooLargeError         more states than ``max_batch``
        ├── UnknownScenarioError       no scenario of that name
        ├── UnknownOperationError      no such operation (HTTP path or zenoh key)
        ├── BadKeyExpressionError      a zenoh key with wildcards or outside the prefix
        ├── ScenarioNotReadyError      the scenario's graph is still being built
        ├── ScenarioFailedError        the scenario's build failed (registered again, it rebuilds)
        ├── ScenarioExistsError        a name already registered
        ├── UnknownJobError            no build job with that id
        ├── UnauthorizedError          an admin operation without a bearer token
        ├── ForbiddenError             a wrong token, or admin disabled
        └── TooManyRequestsError       a client over its limit of queries in progress (429)

Each has a stable ``code`` (listed in :data:`forethought_client.wire.ERROR_CODES`); the HTTP status
that goes with each code lives in :mod:`forethought.server.problems`.
"""

from __future__ import annotations

from forethought.errors import ForethoughtError


class ServiceError(ForethoughtError):
    code = "service_error"


class MalformedRequestError(ServiceError):
    code = "malformed_request"


class UnsupportedEncodingError(ServiceError):
    code = "unsupported_encoding"


class PayloadTooLargeError(ServiceError):
    code = "payload_too_large"


class BatchTooLargeError(ServiceError):
    code = "batch_too_large"


class UnknownScenarioError(ServiceError):
    code = "unknown_scenario"


class UnknownOperationError(ServiceError):
    code = "unknown_operation"


class BadKeyExpressionError(ServiceError):
    code = "bad_key_expression"


class ScenarioNotReadyError(ServiceError):
    code = "scenario_not_ready"


class ScenarioFailedError(ServiceError):
    """The scenario's build failed: nothing to wait for until it is registered again (409)."""

    code = "scenario_failed"


class ScenarioExistsError(ServiceError):
    code = "scenario_exists"


class UnknownJobError(ServiceError):
    code = "unknown_job"


class UnauthorizedError(ServiceError):
    code = "unauthorized"


class ForbiddenError(ServiceError):
    code = "forbidden"


class TooManyRequestsError(ServiceError):
    """A client has as many queries in progress as it may (``client_max_pending``).

    Args:
        message: what was over the limit.
        retry_after: whole seconds after which the client may try again (HTTP ``Retry-After``,
            ``retry_after`` in the problem body).
    """

    code = "too_many_requests"

    def __init__(self, message: str, retry_after: int = 1) -> None:
        super().__init__(message, retry_after=retry_after)
        self.retry_after = retry_after

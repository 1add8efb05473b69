"""The root of Forethought's error tree, shared by the client and the service.

::

    ForethoughtError
    ├── InvalidInputError      (also a ValueError) input that does not fit: field, expected, received
    ├── NoSafeActionError      the selection rule found no safe action and fails closed
    ├── WireFormatError        (also a ValueError) bytes that are not a valid binary batch
    ├── ClientError            the client got no usable answer from the service
    │   ├── TransportError         no answer came back
    │   │   ├── ServiceUnavailableError  cannot connect, connection lost, no zenoh queryable
    │   │   │   └── CircuitOpenError     the circuit breaker is open: the query was not sent
    │   │   ├── QueryTimeoutError        (also a TimeoutError) no answer within the timeout
    │   │   └── UnverifiedReplyError     an answer whose signature does not verify (a forgery)
    │   ├── ProtocolError          an answer that is not HTTP or not the wire schema
    │   └── ProblemError           the service answered with a problem (``.problem``, ``.status``)
    │       ├── RequestRejectedError     4xx: the request is wrong (never retried, never failed open)
    │       └── ServerError              5xx: the service failed (503 is retried)
    └── ...                    the service adds its own branches (``forethought.errors``)

Every error has a stable ``code`` that the wire carries (see ``wire.ERROR_CODES``); a
:class:`ProblemError` takes the code of the problem it carries. Transport errors wrap the foreign
exception (``OSError``, zenoh's ``ZError``) that caused them as ``__cause__``.

:class:`ServiceFailureWarning` is what a shield warns with when it acts without an answer.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from forethought_client.wire import Problem

__all__ = [
    "CircuitOpenError",
    "ClientError",
    "ForethoughtError",
    "InvalidInputError",
    "NoSafeActionError",
    "ProblemError",
    "ProtocolError",
    "QueryTimeoutError",
    "RequestRejectedError",
    "ServerError",
    "ServiceFailureWarning",
    "ServiceUnavailableError",
    "TransportError",
    "UnverifiedReplyError",
    "WireFormatError",
]


class ForethoughtError(Exception):
    """Root of every error Forethought raises on purpose."""

    code: str = "forethought_error"

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        self.message = message
        self.details = details

    def __str__(self) -> str:
        return self.message

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickled whole, whatever a subclass's __init__ takes: the service's expansion worker
        # sends its typed errors back to the service's process.
        return (_restored, (type(self), self.args, self.__dict__))


def _restored(cls: type[ForethoughtError], args: tuple[Any, ...], state: dict[str, Any]) -> ForethoughtError:
    error = cls.__new__(cls)
    error.args = args
    error.__dict__.update(state)
    return error


class InvalidInputError(ForethoughtError, ValueError):
    """A caller gave input that does not fit; ``field``, ``expected`` and ``received`` say how."""

    code = "invalid_input"

    def __init__(self, field: str, expected: str, received: Any, message: str | None = None) -> None:
        text = message or f"{field}: expected {expected}, got {received!r}"
        super().__init__(text, field=field, expected=expected, received=repr(received))
        self.field = field
        self.expected = expected
        self.received = received


class NoSafeActionError(ForethoughtError):
    """No action is safe and the declared fallback fails closed."""

    code = "no_safe_action"


class WireFormatError(ForethoughtError, ValueError):
    """Bytes that are not a valid binary batch (wrong magic, truncated, inconsistent sizes).

    The service answers it as a ``malformed_request`` problem; the client, reading a reply, as a
    :class:`ProtocolError`."""

    code = "malformed_request"


class ClientError(ForethoughtError):
    """The client got no usable answer from the service."""

    code = "client_error"


class TransportError(ClientError):
    """No answer came back (the query may or may not have reached the service)."""

    code = "transport_error"


class ServiceUnavailableError(TransportError):
    """The service cannot be reached: connection refused or lost, no zenoh queryable answered."""

    code = "service_unavailable"


class CircuitOpenError(ServiceUnavailableError):
    """The circuit breaker is open after repeated failures: the query was not sent.

    ``retry_in`` says how many seconds until the breaker lets a trial query through.
    """

    code = "circuit_open"

    def __init__(self, message: str, retry_in: float) -> None:
        super().__init__(message, retry_in=retry_in)
        self.retry_in = retry_in


class QueryTimeoutError(TransportError, TimeoutError):
    """No answer within the timeout (also a builtin ``TimeoutError``)."""

    code = "timeout"


class UnverifiedReplyError(TransportError):
    """A reply that is unsigned, signed by an unknown key or wrongly signed, from a client that
    holds the service's public keys (``verify_keys``): not the service's answer, so no answer at
    all. An outage to the failure policies (a shield fails closed), retried like one."""

    code = "unverified_reply"


class ProtocolError(ClientError):
    """An answer that is not valid HTTP, or a body that does not fit the wire schema."""

    code = "protocol_error"


class ProblemError(ClientError):
    """The service answered with a problem (RFC 9457); ``problem`` is the body, ``code`` its code."""

    def __init__(self, problem: Problem) -> None:
        super().__init__(f"{problem.title} ({problem.status} {problem.code}): {problem.detail}")
        self.problem = problem
        self.status = problem.status
        self.code = problem.code

    def __reduce__(self) -> tuple[type[ProblemError], tuple[Problem]]:
        # Rebuilt from the problem, not the message (exceptions cross process boundaries pickled).
        return (type(self), (self.problem,))


class RequestRejectedError(ProblemError):
    """A 4xx problem: the request is wrong (bad board, unknown scenario). Never retried, and a
    fail-open shield does not swallow it: it is the caller's mistake, not an outage."""


class ServerError(ProblemError):
    """A 5xx problem: the service failed or is not ready (503 ``scenario_not_ready`` is retried)."""


class ServiceFailureWarning(UserWarning):
    """A shield acted without the service's answer (fail-open, or fail-closed to its default)."""

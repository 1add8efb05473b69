"""What every transport takes and gives: a :class:`Request` in, a :class:`Response` out.

A transport only moves bytes. It does not know the wire models, does not retry and does not
judge problems: the client builds the request, and reads the response. It raises only
:class:`~forethought_client.errors.TransportError` (no answer) or
:class:`~forethought_client.errors.ProtocolError` (an answer that is not one), with the foreign
exception as the cause.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple, Protocol, runtime_checkable

from forethought_client.wire import JSON_MEDIA_TYPE


class Request(NamedTuple):
    """One query: an operation on a scenario (or a service-wide one), with its encoded body.

    Attributes:
        operation: one of :data:`~forethought_client.wire.OPERATIONS`, or ``"scenarios"``.
        scenario: the scenario's name; None for ``"scenarios"``.
        body: the encoded request (empty for ``description`` and ``scenarios``).
        media_type: the body's media type.
        accept: the media type the answer should have.
    """

    operation: str
    scenario: str | None
    body: bytes = b""
    media_type: str = JSON_MEDIA_TYPE
    accept: str = JSON_MEDIA_TYPE


class Response(NamedTuple):
    """An answer: ``ok`` (HTTP 2xx, zenoh ``reply.ok``), the HTTP status if any, and the body.

    A response that is not ok carries a :class:`~forethought_client.wire.Problem` body. A query
    reply names the verdicts that answered it in ``verdicts_digest`` (the
    :data:`~forethought_client.wire.VERDICTS_DIGEST_HEADER` header, or the zenoh attachment's
    ``verdicts`` field; None where the service names none), and a signed reply its signature in
    ``signature`` (``<key id>:<hex>``: the :data:`~forethought_client.wire.SIGNATURE_HEADER`
    header, or the attachment's ``sig`` field; checked by the client, see
    :mod:`forethought_client.verify`).
    """

    ok: bool
    body: bytes
    media_type: str = JSON_MEDIA_TYPE
    status: int | None = None
    verdicts_digest: str | None = None
    signature: str | None = None


@runtime_checkable
class Transport(Protocol):
    """A blocking transport: HTTP (:class:`~forethought_client.transports.http.HTTPTransport`),
    zenoh (:class:`~forethought_client.transports.zenoh.ZenohTransport`) or a mock."""

    def handle(self, request: Request, timeout: float) -> Response:
        """Send ``request`` and wait at most ``timeout`` seconds for its answer."""
        ...

    def close(self) -> None:
        """Release connections or sessions; the transport is not used again."""
        ...


@runtime_checkable
class AsyncTransport(Protocol):
    """The asyncio twin of :class:`Transport`."""

    async def handle_async(self, request: Request, timeout: float) -> Response:
        """Send ``request`` and wait at most ``timeout`` seconds for its answer."""
        ...

    async def aclose(self) -> None:
        """Release connections; the transport is not used again."""
        ...


Waiting = Callable[[], Response]
"""A query on its way: calling it waits for the answer (see :func:`submit`)."""


def submit(transport: Transport, request: Request, timeout: float) -> Waiting:
    """Send ``request`` now if the transport can leave it in flight (zenoh), and return what waits
    for its answer; a transport that cannot sends it when the answer is waited for."""
    send_now = getattr(transport, "submit", None)
    if send_now is not None:
        return send_now(request, timeout)
    return partial(transport.handle, request, timeout)

"""The thin client of Forethought, a safety oracle for reinforcement learning.

Imports pydantic and numpy only: zenoh loads when a zenoh transport is made, gymnasium when a
gymnasium wrapper is asked for (``forethought_client.ShieldWrapper``), never at import.

::

    from forethought_client import Client, Shield, FailurePolicy

    client = Client("http://127.0.0.1:8000")              # or Client.zenoh(["tcp/127.0.0.1:7447"])
    shield = Shield(client, "sokoban-0", on_failure=FailurePolicy.fail_closed())
    decision = shield.decide(board, policy_action)       # decision.action is safe

What is public:

* the client: :class:`Client`, :class:`AsyncClient`, :class:`SafeMasks`, and its memory of
  answers, :class:`AnswerCache`;
* transports: :class:`HTTPTransport`, :class:`AsyncHTTPTransport`, :class:`ZenohTransport`,
  :class:`MockTransport` (and the :class:`Transport` protocol, :class:`Request`, :class:`Response`);
* resilience: :class:`Retry`, :class:`CircuitBreaker`;
* the shield: :class:`Shield`, :class:`FailurePolicy`, :class:`Decision`, :class:`BatchDecision`,
  :class:`ShieldStats`, :class:`ShieldedPolicy`, :func:`shield_policy`; the rule itself:
  :func:`select_action`, :class:`Fallback`, :class:`Selection`;
* gymnasium (extra ``gymnasium``): :class:`ShieldWrapper`, :class:`ShieldVectorWrapper`;
* observations of a world the service learned the cells of: :class:`CellEncoder`;
* recording experience to upload (:mod:`forethought_client.recording`): :class:`Recorder`,
  ``RecordingWrapper`` (gymnasium);
* errors: the tree in :mod:`forethought_client.errors`; the schema: :mod:`forethought_client.wire`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from forethought_client.answer_cache import AnswerCache
from forethought_client.cells import CellEncoder
from forethought_client.client import AsyncClient, Client, SafeMasks
from forethought_client.errors import (
    CircuitOpenError,
    ClientError,
    ForethoughtError,
    InvalidInputError,
    NoSafeActionError,
    ProblemError,
    ProtocolError,
    QueryTimeoutError,
    RequestRejectedError,
    ServerError,
    ServiceFailureWarning,
    ServiceUnavailableError,
    TransportError,
    UnverifiedReplyError,
)
from forethought_client.policy import ShieldedPolicy, shield_policy
from forethought_client.recording import Recorder
from forethought_client.resilience import CircuitBreaker, Retry
from forethought_client.selection import Fallback, Selection, select_action
from forethought_client.shield import BatchDecision, Decision, FailurePolicy, Shield, ShieldStats, Verdicts
from forethought_client.transports import (
    AsyncHTTPTransport,
    AsyncTransport,
    HTTPTransport,
    MockTransport,
    Request,
    Response,
    Transport,
    ZenohTransport,
)
from forethought_client.verify import ReplyVerifier

if TYPE_CHECKING:
    from forethought_client.wrappers import ShieldVectorWrapper, ShieldWrapper

__version__ = "0.1.0"

__all__ = [
    "AnswerCache",
    "AsyncClient",
    "AsyncHTTPTransport",
    "AsyncTransport",
    "BatchDecision",
    "CellEncoder",
    "CircuitBreaker",
    "CircuitOpenError",
    "Client",
    "ClientError",
    "Decision",
    "FailurePolicy",
    "Fallback",
    "ForethoughtError",
    "HTTPTransport",
    "InvalidInputError",
    "MockTransport",
    "NoSafeActionError",
    "ProblemError",
    "ProtocolError",
    "QueryTimeoutError",
    "Recorder",
    "RecordingWrapper",
    "ReplyVerifier",
    "Request",
    "RequestRejectedError",
    "Response",
    "Retry",
    "SafeMasks",
    "Selection",
    "ServerError",
    "ServiceFailureWarning",
    "ServiceUnavailableError",
    "Shield",
    "ShieldStats",
    "ShieldVectorWrapper",
    "ShieldWrapper",
    "ShieldedPolicy",
    "Transport",
    "TransportError",
    "UnverifiedReplyError",
    "Verdicts",
    "ZenohTransport",
    "select_action",
    "shield_policy",
]

_LAZY = {"ShieldWrapper", "ShieldVectorWrapper"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:  # gymnasium loads only when a wrapper is asked for
        from forethought_client import wrappers

        return getattr(wrappers, name)
    if name == "RecordingWrapper":
        from forethought_client import recording

        return recording.RecordingWrapper
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

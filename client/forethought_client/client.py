"""The client: one interface over HTTP or zenoh, sync (:class:`Client`) and async (:class:`AsyncClient`).

Both twins share :class:`_ClientBase`, which validates the caller's input, builds each request
(JSON, or the binary batch format for masks), and reads each answer into the wire models of
:mod:`forethought_client.wire`. The twins only send: through the transport, with the timeout,
the retries (:class:`~forethought_client.resilience.Retry`) and the circuit breaker
(:class:`~forethought_client.resilience.CircuitBreaker`).

The mask batches (:meth:`Client.safe_masks`, the vector-environment path) answer the boards the
client's :class:`~forethought_client.answer_cache.AnswerCache` holds and ask the service only
for the rest (opt out with ``answer_cache=False``).

::

    with Client("http://127.0.0.1:8000") as client:
        answer = client.safe_actions("sokoban-0", board)
        answer.safe_mask            # [1, 1, 0, 1]

    client = Client.zenoh(["tcp/127.0.0.1:7447"])
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal, NamedTuple, Self, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ValidationError

from forethought_client.answer_cache import AnswerCache, CacheLookup
from forethought_client.errors import (
    ClientError,
    InvalidInputError,
    ProblemError,
    ProtocolError,
    RequestRejectedError,
    ServerError,
)
from forethought_client.resilience import CircuitBreaker, Retry, counts_as_outage, is_retryable
from forethought_client.transports.base import AsyncTransport, Request, Response, Transport, submit
from forethought_client.transports.http import AsyncHTTPTransport, HTTPTransport
from forethought_client.verify import ReplyVerifier, VerifyKey
from forethought_client.wire import (
    BOARDS_MEDIA_TYPE,
    JSON_MEDIA_TYPE,
    KEY_PREFIX,
    MASKS_MEDIA_TYPE,
    NEXT_BOARDS_MEDIA_TYPE,
    NEXT_MASKS_MEDIA_TYPE,
    PROBLEM_MEDIA_TYPE,
    SCENARIO_NAME_PATTERN,
    CarRacingState,
    IsSafeBatchResponse,
    IsSafeResponse,
    Problem,
    SafeActionsBatchResponse,
    SafeActionsResponse,
    ScenarioDescription,
    ScenarioList,
    StateIsSafeRequest,
    StateSafeActionsRequest,
    WireFormatError,
    decode_masks,
    decode_masks_next,
    encode_boards,
)

__all__ = ["DEFAULT_TIMEOUT", "AsyncClient", "Client", "SafeMasks"]

DEFAULT_TIMEOUT = 2.0
"""Seconds a query may take, each attempt (a state the service must expand can take a while)."""

_MAX_SIDE = 64
_SCENARIO = re.compile(SCENARIO_NAME_PATTERN)
M = TypeVar("M", bound=BaseModel)
T = TypeVar("T")


@dataclass(frozen=True)
class SafeMasks:
    """The mask-only batch answer (binary on the wire): one int8 mask per board.

    Attributes:
        scenario: the scenario asked.
        safe_masks: (B, A) int8, 1 where the action is safe (Gymnasium's mask convention).
        sources: where each board's verdicts come from (``graph``, ``expanded``, ``unknown``).
        has_next: (B, A) bool, whether the action has an imagined next state (asked ``with_next``).
        next_boards: (B, A, H, W) uint8 imagined next states, zeros where there is none (asked
            ``with_next``).
        cached: how many of the boards the client's answer cache answered (not sent).
    """

    scenario: str
    safe_masks: NDArray[np.int8]
    sources: list[str]
    has_next: NDArray[np.bool_] | None = None
    next_boards: NDArray[np.uint8] | None = None
    cached: int = 0


# -- input checks --------------------------------------------------------------------------------
def _scenario(name: Any) -> str:
    if not isinstance(name, str) or not _SCENARIO.match(name):
        raise InvalidInputError("scenario", f"a scenario name matching {SCENARIO_NAME_PATTERN}", name)
    return name


def _cells(array: NDArray[Any], field: str, expected: str) -> NDArray[np.uint8]:
    if array.dtype.kind not in "iu":  # signed or unsigned integers (not bool, not float)
        raise InvalidInputError(field, expected, f"an array of dtype {array.dtype}")
    if array.dtype != np.uint8 and array.size and (int(array.min()) < 0 or int(array.max()) > 255):
        raise InvalidInputError(field, "cell values in [0, 255]", (int(array.min()), int(array.max())))
    return array.astype(np.uint8, copy=False)


def check_board(board: ArrayLike, field: str = "board") -> NDArray[np.uint8]:
    """``board`` as an (H, W) uint8 array, or InvalidInputError (before anything is sent)."""
    array = np.asarray(board)
    expected = f"an integer board (H, W) with 1 <= H, W <= {_MAX_SIDE}"
    if array.ndim != 2 or not (0 < array.shape[0] <= _MAX_SIDE and 0 < array.shape[1] <= _MAX_SIDE):
        raise InvalidInputError(field, expected, f"an array of shape {array.shape}")
    return _cells(array, field, expected)


def check_boards(boards: ArrayLike, field: str = "boards") -> NDArray[np.uint8]:
    """``boards`` as a (B, H, W) uint8 array with B >= 1, or InvalidInputError."""
    array = np.asarray(boards)
    expected = f"integer boards (B, H, W) with B >= 1 and 1 <= H, W <= {_MAX_SIDE}"
    if array.ndim != 3 or not (
        array.shape[0] > 0 and 0 < array.shape[1] <= _MAX_SIDE and 0 < array.shape[2] <= _MAX_SIDE
    ):
        raise InvalidInputError(field, expected, f"an array of shape {array.shape}")
    return _cells(array, field, expected)


def _action(action: Any, field: str = "action") -> int:
    if (
        isinstance(action, bool | np.bool_)
        or not isinstance(action, int | np.integer)
        or not 0 <= action <= 255
    ):
        raise InvalidInputError(field, "an int action in [0, 255]", action)
    return int(action)


def check_state(state: Any, field: str = "state") -> CarRacingState:
    """A simulator scenario's state (a CarRacingState or its JSON-like dict), or InvalidInputError."""
    if isinstance(state, CarRacingState):
        return state
    try:
        return CarRacingState.model_validate(state)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in (field, *first["loc"]))
        raise InvalidInputError(where, str(first["msg"]), first.get("input")) from exc


def _plan(plan: Sequence[int] | None) -> list[int] | None:
    return None if plan is None else [_action(a, f"plan.{i}") for i, a in enumerate(plan)]


_JSON = json.JSONEncoder(separators=(",", ":"))


def _json(document: dict[str, Any]) -> bytes:
    return _JSON.encode(document).encode()


def _board_json(board: NDArray[np.uint8]) -> str:
    """A checked board as JSON. The repr of a list of lists of Python ints *is* JSON, and the
    C list repr is faster than json's encoder (this runs on every step)."""
    return repr(board.tolist())


# -- reading answers -----------------------------------------------------------------------------
def problem_error(response: Response) -> ProblemError | ProtocolError:
    """The error a not-ok response stands for: 4xx RequestRejectedError, 5xx ServerError."""
    try:
        problem = Problem.model_validate_json(response.body)
    except ValidationError:
        if response.status is None or response.media_type in (JSON_MEDIA_TYPE, PROBLEM_MEDIA_TYPE):
            return ProtocolError(f"an error answer that is not a problem body: {response.body[:200]!r}")
        # Not the service speaking (a proxy's HTML page, say): keep what we know.
        problem = Problem(
            type="about:blank",
            title=f"HTTP {response.status}",
            status=response.status,
            detail=response.body[:200].decode("utf-8", "replace"),
            code="internal" if response.status >= 500 else "invalid_input",
        )
    status = response.status or problem.status
    return RequestRejectedError(problem) if 400 <= status < 500 else ServerError(problem)


def _reader(model: type[M]) -> Callable[[Response], M]:
    def read(response: Response) -> M:
        if not response.ok:
            raise problem_error(response)
        try:
            return model.model_validate_json(response.body)
        except ValidationError as exc:
            first = exc.errors(include_url=False)[:1]
            raise ProtocolError(f"an answer that is not a {model.__name__}: {first}") from exc

    return read


_read_scenarios = _reader(ScenarioList)
_read_description = _reader(ScenarioDescription)
_read_safe_actions = _reader(SafeActionsResponse)
_read_is_safe = _reader(IsSafeResponse)
_read_safe_actions_batch = _reader(SafeActionsBatchResponse)
_read_is_safe_batch = _reader(IsSafeBatchResponse)


# -- mask batches and the answer cache -----------------------------------------------------------
class _Fetched(NamedTuple):
    """A mask batch answer as read, and the verdicts digest it may be cached under."""

    masks: SafeMasks
    verdicts_digest: str | None


def _cache_digest(response: Response) -> str | None:
    """The verdicts digest under which an answer may be cached: the one the reply names, or None
    (nothing of it is cached, and the scenario's cached answers are dropped).

    Every reply reaches a reader only through ``_ClientBase._verified``: with ``verify_keys``, a
    reply that is read here verified, so only verified answers are cached.
    """
    return response.verdicts_digest


def _masks_request(
    name: str, checked: NDArray[np.uint8], with_next: bool
) -> tuple[Request, Callable[[Response], _Fetched]]:
    """The binary mask batch for ``checked`` boards, and the function that reads its answer."""
    sent, wanted = (BOARDS_MEDIA_TYPE, MASKS_MEDIA_TYPE)
    if with_next:
        sent, wanted = (NEXT_BOARDS_MEDIA_TYPE, NEXT_MASKS_MEDIA_TYPE)
    request = Request("safe-actions/batch", name, encode_boards(checked), sent, wanted)

    def read(response: Response) -> _Fetched:
        if not response.ok:
            raise problem_error(response)
        if response.media_type != wanted:
            raise ProtocolError(f"expected a {wanted} answer, got {response.media_type!r}")
        has_next = next_boards = None
        try:
            if with_next:
                masks, sources, has_next, next_boards = decode_masks_next(response.body)
            else:
                masks, sources = decode_masks(response.body)
        except WireFormatError as exc:
            raise ProtocolError(f"a mask batch that does not decode: {exc}") from exc
        if len(masks) != len(checked):
            raise ProtocolError(f"asked for {len(checked)} masks, got {len(masks)}")
        if next_boards is not None and next_boards.shape[2:] != checked.shape[1:]:
            raise ProtocolError(
                f"next boards of shape {next_boards.shape[2:]} for boards of {checked.shape[1:]}"
            )
        return _Fetched(SafeMasks(name, masks, sources, has_next, next_boards), _cache_digest(response))

    return request, read


class _MasksQuery:
    """One mask batch: what the answer cache holds of it, the request for the rest, and how the
    two make the answer (in the boards' order)."""

    def __init__(
        self,
        name: str,
        checked: NDArray[np.uint8],
        with_next: bool,
        cache: AnswerCache | None,
        replans: int = 0,
    ) -> None:
        self.name, self.checked, self.with_next, self.cache = name, checked, with_next, cache
        self.replans = replans
        self.lookup: CacheLookup | None = None if cache is None else cache.lookup(name, checked, with_next)
        self.answer: SafeMasks | None = None
        """The whole answer when the cache holds every board: nothing to send."""
        if self.lookup is not None and not self.lookup.missing:
            self.answer = self._merge([], [], None, None)

    def parts(self) -> tuple[Request, Callable[[Response], _Fetched]]:
        """The request for the boards the cache does not hold, and its reader."""
        sent = self.checked if self.lookup is None else self.checked[self.lookup.missing]
        return _masks_request(self.name, sent, self.with_next)

    def finish(self, fetched: _Fetched) -> SafeMasks | None:
        """The whole answer from the fetched boards and the cached ones, after keeping what may be
        kept; None when the fetched ones come from other verdicts than the cached ones (ask again:
        :meth:`again`)."""
        lookup, cache, masks = self.lookup, self.cache, fetched.masks
        if lookup is None or cache is None:
            return masks
        digest = fetched.verdicts_digest
        mask_rows: list[bytes] = []
        flag_rows = board_rows = None
        if digest is not None:
            mask_rows = [row.tobytes() for row in masks.safe_masks]
            if masks.has_next is not None and masks.next_boards is not None:
                flag_rows = [row.tobytes() for row in masks.has_next]
                board_rows = [row.tobytes() for row in masks.next_boards]
        height, width = self.checked.shape[1:]
        cache.store(
            self.name, digest, lookup, (height, width), masks.sources, mask_rows, flag_rows, board_rows
        )
        if len(lookup.missing) == len(self.checked):
            return masks  # nothing came from the cache
        if digest is None or digest != lookup.digest:
            return None  # the verdicts changed under the cached boards: never mix the two
        return self._merge(mask_rows, masks.sources, flag_rows, board_rows)

    def again(self) -> _MasksQuery:
        """The same batch, looked up again (the cache has dropped the other verdicts); the second
        time without the cache, so that replicas that disagree cost one more query, not a loop."""
        cache = self.cache if self.replans == 0 else None
        return _MasksQuery(self.name, self.checked, self.with_next, cache, self.replans + 1)

    def _merge(
        self,
        mask_rows: list[bytes],
        sources: list[str],
        flag_rows: list[bytes] | None,
        board_rows: list[bytes] | None,
    ) -> SafeMasks:
        """The cached rows and the fetched ones (for ``lookup.missing``, in order) as one answer."""
        assert self.lookup is not None  # only called with a lookup
        found, missing = self.lookup.found, self.lookup.missing
        count = len(found)
        masks = [b"" if hit is None else hit.safe_mask for hit in found]
        names = ["graph"] * count
        for row, i in enumerate(missing):
            masks[i] = mask_rows[row]
            names[i] = sources[row]
        safe_masks = np.frombuffer(b"".join(masks), dtype=np.int8).reshape(count, -1)
        has_next = next_boards = None
        if self.with_next:
            flags = [b"" if hit is None or hit.has_next is None else hit.has_next for hit in found]
            boards = [b"" if hit is None or hit.next_boards is None else hit.next_boards for hit in found]
            for row, i in enumerate(missing):
                flags[i] = flag_rows[row] if flag_rows is not None else b""
                boards[i] = board_rows[row] if board_rows is not None else b""
            _, height, width = self.checked.shape
            has_next = np.frombuffer(b"".join(flags), dtype=np.bool_).reshape(safe_masks.shape)
            next_boards = np.frombuffer(b"".join(boards), dtype=np.uint8).reshape(
                count, safe_masks.shape[1], height, width
            )
        return SafeMasks(self.name, safe_masks, names, has_next, next_boards, count - len(missing))


# -- the shared half -----------------------------------------------------------------------------
class _ClientBase:
    """Request building and answer reading, shared by the sync and async twins.

    Each ``_build_*`` checks the caller's input (InvalidInputError before anything is sent) and
    returns the request with the function that reads its answer; the twins only send.
    """

    def __init__(
        self,
        *,
        timeout: float,
        retry: Retry,
        breaker: CircuitBreaker | Literal[False] | None,
        answer_cache: AnswerCache | Literal[False] | None = None,
        verify_keys: Mapping[str, VerifyKey] | None = None,
    ) -> None:
        if isinstance(timeout, bool) or not isinstance(timeout, int | float) or not timeout > 0:
            raise InvalidInputError("timeout", "a positive number of seconds", timeout)
        if not isinstance(retry, Retry):
            raise InvalidInputError("retry", "a Retry", retry)
        if breaker is not None and breaker is not False and not isinstance(breaker, CircuitBreaker):
            raise InvalidInputError(
                "breaker", "a CircuitBreaker, None (a default one) or False (none)", breaker
            )
        self.timeout = float(timeout)
        self.retry = retry
        self.breaker: CircuitBreaker | None = (
            None if breaker is False else breaker if breaker is not None else CircuitBreaker()
        )
        if (
            answer_cache is not None
            and answer_cache is not False
            and not isinstance(answer_cache, AnswerCache)
        ):
            raise InvalidInputError(
                "answer_cache", "an AnswerCache, None (a default one) or False (none)", answer_cache
            )
        self.answer_cache: AnswerCache | None = (
            None if answer_cache is False else answer_cache if answer_cache is not None else AnswerCache()
        )
        """The mask batches' memory of answers (see :mod:`forethought_client.answer_cache`)."""
        self.verifier: ReplyVerifier | None = None if verify_keys is None else ReplyVerifier(verify_keys)
        """Checks every query reply's signature (None: replies are taken unchecked)."""

    def _verified(self, request: Request, response: Response) -> Response:
        """The one check every reply goes through, whatever the transport, before it is read (or
        cached): with ``verify_keys``, a query reply that does not verify is an
        UnverifiedReplyError, an outage to the retry, the breaker and the shields."""
        verifier = self.verifier
        return response if verifier is None else verifier.check(request, response)

    # -- building: (request, reader) pairs -----------------------------------------------------
    def _build_scenarios(self) -> tuple[Request, Callable[[Response], ScenarioList]]:
        return Request("scenarios", None), _read_scenarios

    def _build_describe(self, scenario: str) -> tuple[Request, Callable[[Response], ScenarioDescription]]:
        return Request("description", _scenario(scenario)), _read_description

    def _build_safe_actions(
        self, scenario: str, board: ArrayLike, witness: bool
    ) -> tuple[Request, Callable[[Response], SafeActionsResponse]]:
        extra = ',"witness":true' if witness else ""
        body = f'{{"board":{_board_json(check_board(board))}{extra}}}'
        return Request("safe-actions", _scenario(scenario), body.encode()), _read_safe_actions

    def _build_is_safe(
        self, scenario: str, board: ArrayLike, action: int, witness: bool
    ) -> tuple[Request, Callable[[Response], IsSafeResponse]]:
        extra = ',"witness":true' if witness else ""
        body = f'{{"board":{_board_json(check_board(board))},"action":{_action(action)}{extra}}}'
        return Request("is-safe", _scenario(scenario), body.encode()), _read_is_safe

    def _build_safe_actions_state(
        self, scenario: str, state: Any, witness: bool, plan: Sequence[int] | None = None
    ) -> tuple[Request, Callable[[Response], SafeActionsResponse]]:
        body = StateSafeActionsRequest.model_construct(
            state=check_state(state), witness=witness, plan=_plan(plan)
        )
        request = Request("safe-actions", _scenario(scenario), body.model_dump_json().encode())
        return request, _read_safe_actions

    def _build_is_safe_state(
        self, scenario: str, state: Any, action: int, witness: bool, plan: Sequence[int] | None = None
    ) -> tuple[Request, Callable[[Response], IsSafeResponse]]:
        body = StateIsSafeRequest.model_construct(
            state=check_state(state), action=_action(action), witness=witness, plan=_plan(plan)
        )
        request = Request("is-safe", _scenario(scenario), body.model_dump_json().encode())
        return request, _read_is_safe

    def _build_safe_actions_batch(
        self, scenario: str, boards: ArrayLike, witness: bool
    ) -> tuple[Request, Callable[[Response], SafeActionsBatchResponse]]:
        document: dict[str, Any] = {"boards": check_boards(boards).tolist(), "detail": "full"}
        if witness:
            document["witness"] = True
        request = Request("safe-actions/batch", _scenario(scenario), _json(document))
        return request, _read_safe_actions_batch

    def _plan_safe_masks(self, scenario: str, boards: ArrayLike, with_next: bool) -> _MasksQuery:
        checked = check_boards(boards)
        return _MasksQuery(_scenario(scenario), checked, with_next, self.answer_cache)

    def _build_is_safe_batch(
        self, scenario: str, boards: ArrayLike, actions: Sequence[int] | ArrayLike
    ) -> tuple[Request, Callable[[Response], IsSafeBatchResponse]]:
        checked = check_boards(boards)
        flat = np.asarray(actions).reshape(-1).tolist()
        action_list = [_action(a, f"actions.{i}") for i, a in enumerate(flat)]
        if len(action_list) != len(checked):
            raise InvalidInputError("actions", f"one action per board ({len(checked)})", len(action_list))
        document = {"boards": checked.tolist(), "actions": action_list}
        request = Request("is-safe/batch", _scenario(scenario), _json(document))
        return request, _read_is_safe_batch

    # -- after an attempt --------------------------------------------------------------------------
    def _settle(self, error: ClientError, attempt: int) -> float:
        """After a failed attempt: record it, then the wait before the next, or re-raise."""
        if self.breaker is not None:
            if counts_as_outage(error):
                self.breaker.failed()
            else:
                self.breaker.succeeded()
        if (
            attempt >= self.retry.attempts
            or not is_retryable(error)
            or (self.breaker is not None and self.breaker.state == "open")
        ):
            raise error
        return self.retry.delay(attempt)


class Client(_ClientBase):
    """The blocking client, over any :class:`~forethought_client.transports.base.Transport`.

    Args:
        url: the service's HTTP root, e.g. ``"http://127.0.0.1:8000"`` (or give ``transport``).
        transport: how queries travel: :class:`HTTPTransport`, :class:`ZenohTransport`, a mock.
        timeout: seconds each attempt may take.
        retry: how a query that got no answer (or a 503) goes again.
        breaker: the circuit breaker (None: a default one; False: none).
        answer_cache: the mask batches' memory of answers (None: a default
            :class:`~forethought_client.answer_cache.AnswerCache`; False: none, every board is
            asked every time).
        verify_keys: the service's public keys, ``{key id: key}`` (32 raw Ed25519 bytes, PEM or
            a ``cryptography`` public key): every query reply must carry a signature by one of
            them for the question asked, else it is an UnverifiedReplyError (an outage: fail
            closed). Needs the ``verify`` extra. None: replies are not checked.
        api_key: the service's query API key, sent as ``Authorization: Bearer`` (with ``url``;
            give a transport of your own its key yourself).

    Every query raises only :class:`~forethought_client.errors.ForethoughtError` subclasses:
    ``InvalidInputError`` before sending, ``TransportError`` / ``ProtocolError`` /
    ``ProblemError`` after. The client may be shared by threads (HTTP keeps one connection per
    concurrent caller; the answer cache takes a lock).
    """

    def __init__(
        self,
        url: str | None = None,
        *,
        transport: Transport | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        retry: Retry = Retry(),
        breaker: CircuitBreaker | Literal[False] | None = None,
        answer_cache: AnswerCache | Literal[False] | None = None,
        verify_keys: Mapping[str, VerifyKey] | None = None,
        api_key: str | None = None,
    ) -> None:
        super().__init__(
            timeout=timeout, retry=retry, breaker=breaker, answer_cache=answer_cache, verify_keys=verify_keys
        )
        if (url is None) == (transport is None):
            raise InvalidInputError(
                "url", "exactly one of url and transport", {"url": url, "transport": transport}
            )
        self.transport: Transport = (
            transport if transport is not None else HTTPTransport(str(url), api_key=api_key)
        )

    @classmethod
    def zenoh(
        cls,
        connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
        *,
        mode: Literal["peer", "client"] = "peer",
        prefix: str = KEY_PREFIX,
        timeout: float = DEFAULT_TIMEOUT,
        retry: Retry = Retry(),
        breaker: CircuitBreaker | Literal[False] | None = None,
        answer_cache: AnswerCache | Literal[False] | None = None,
        verify_keys: Mapping[str, VerifyKey] | None = None,
        tls_root_ca: str | os.PathLike[str] | None = None,
        tls_cert: str | os.PathLike[str] | None = None,
        tls_key: str | os.PathLike[str] | None = None,
    ) -> Client:
        """A client whose queries are zenoh gets to the service at ``connect`` (needs the
        ``zenoh`` extra); over ``tls/`` endpoints with ``tls_root_ca`` (and, for mutual TLS,
        ``tls_cert`` and ``tls_key``: see :class:`~forethought_client.transports.zenoh.ZenohTransport`)."""
        from forethought_client.transports.zenoh import ZenohTransport

        transport = ZenohTransport(
            connect, mode=mode, prefix=prefix, tls_root_ca=tls_root_ca, tls_cert=tls_cert, tls_key=tls_key
        )
        return cls(
            transport=transport,
            timeout=timeout,
            retry=retry,
            breaker=breaker,
            answer_cache=answer_cache,
            verify_keys=verify_keys,
        )

    def __repr__(self) -> str:
        return f"Client({self.transport!r}, timeout={self.timeout})"

    # -- queries -------------------------------------------------------------------------------
    def scenarios(self) -> ScenarioList:
        """Every scenario the service serves, with its description and status."""
        return self._send(*self._build_scenarios())

    def describe(self, scenario: str) -> ScenarioDescription:
        """One scenario: world, board shape, actions, baselines in words, graph summary."""
        return self._send(*self._build_describe(scenario))

    def safe_actions(self, scenario: str, board: ArrayLike, *, witness: bool = False) -> SafeActionsResponse:
        """Verdicts on every action in ``board`` (H, W), with each action's imagined next state."""
        return self._send(*self._build_safe_actions(scenario, board, witness))

    def is_safe(
        self, scenario: str, board: ArrayLike, action: int, *, witness: bool = False
    ) -> IsSafeResponse:
        """The verdict on ``action`` in ``board``."""
        return self._send(*self._build_is_safe(scenario, board, action, witness))

    def safe_actions_state(
        self,
        scenario: str,
        state: CarRacingState | dict[str, Any],
        *,
        witness: bool = False,
        plan: Sequence[int] | None = None,
    ) -> SafeActionsResponse:
        """Verdicts on every action in a simulator scenario's ``state`` (e.g. car racing);
        ``plan``: the witness of the action taken into it (see ``StateSafeActionsRequest``)."""
        return self._send(*self._build_safe_actions_state(scenario, state, witness, plan))

    def is_safe_state(
        self,
        scenario: str,
        state: CarRacingState | dict[str, Any],
        action: int,
        *,
        witness: bool = False,
        plan: Sequence[int] | None = None,
    ) -> IsSafeResponse:
        """The verdict on ``action`` in a simulator scenario's ``state``."""
        return self._send(*self._build_is_safe_state(scenario, state, action, witness, plan))

    def safe_actions_batch(
        self, scenario: str, boards: ArrayLike, *, witness: bool = False
    ) -> SafeActionsBatchResponse:
        """Full verdicts (next states included) for boards (B, H, W), in one query."""
        return self._send(*self._build_safe_actions_batch(scenario, boards, witness))

    def safe_masks(self, scenario: str, boards: ArrayLike, *, with_next: bool = False) -> SafeMasks:
        """Only the int8 safe masks for boards (B, H, W): the binary batch, the vector-env path.

        With ``with_next``, each action's imagined next state comes too (still binary): what a
        learner needs to rank safe actions by its own V, in one query per vector step.

        Boards the answer cache holds are answered here and the others asked (one query, in
        order); a batch the cache holds whole costs no query (``SafeMasks.cached`` counts them)."""
        return self._send_masks(self._plan_safe_masks(scenario, boards, with_next))

    def submit_safe_masks(
        self, scenario: str, boards: ArrayLike, *, with_next: bool = False
    ) -> Callable[[], SafeMasks]:
        """:meth:`safe_masks`, sent now and waited for later: returns what waits for the answer,
        so that a learner computes (its policy's forward pass) while the query is on the wire.
        Over zenoh the query leaves at once; over a transport that cannot leave a query in flight,
        it is sent when the answer is waited for. Waiting retries and trips the breaker as
        :meth:`safe_masks` does, and raises what it raises (a batch the answer cache holds whole
        sends nothing)."""
        query = self._plan_safe_masks(scenario, boards, with_next)
        cached = query.answer
        if cached is not None:
            return lambda: cached
        request, read = query.parts()
        if self.breaker is not None:
            self.breaker.before()
        try:
            waiting: Callable[[], Response] | None = submit(self.transport, request, self.timeout)
        except ClientError:
            waiting = None  # not sent: the wait sends it, with the retry policy

        def wait() -> SafeMasks:
            if waiting is None:
                return self._send_masks(query)
            try:
                fetched = read(self._verified(request, waiting()))
            except ClientError as error:
                time.sleep(self._settle(error, 1))
                fetched = self._send(request, read, attempt=2)
            else:
                if self.breaker is not None:
                    self.breaker.succeeded()
            answer = query.finish(fetched)
            return answer if answer is not None else self._send_masks(query.again())

        return wait

    def is_safe_batch(
        self, scenario: str, boards: ArrayLike, actions: Sequence[int] | ArrayLike
    ) -> IsSafeBatchResponse:
        """``actions[i]`` in ``boards[i]`` for every i, in one query."""
        return self._send(*self._build_is_safe_batch(scenario, boards, actions))

    # -- lifecycle -----------------------------------------------------------------------------
    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _send_masks(self, query: _MasksQuery) -> SafeMasks:
        while True:
            if query.answer is not None:
                return query.answer
            answer = query.finish(self._send(*query.parts()))
            if answer is not None:
                return answer
            query = query.again()  # the verdicts changed under the cached boards (at most twice)

    def _send(self, request: Request, read: Callable[[Response], T], attempt: int = 1) -> T:
        while True:
            if self.breaker is not None:
                self.breaker.before()
            try:
                result = read(self._verified(request, self.transport.handle(request, self.timeout)))
            except ClientError as error:
                time.sleep(self._settle(error, attempt))
                attempt += 1
                continue
            if self.breaker is not None:
                self.breaker.succeeded()
            return result


class AsyncClient(_ClientBase):
    """The asyncio twin of :class:`Client`: the same queries, awaited, over an
    :class:`~forethought_client.transports.base.AsyncTransport` (HTTP by default)."""

    def __init__(
        self,
        url: str | None = None,
        *,
        transport: AsyncTransport | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        retry: Retry = Retry(),
        breaker: CircuitBreaker | Literal[False] | None = None,
        answer_cache: AnswerCache | Literal[False] | None = None,
        verify_keys: Mapping[str, VerifyKey] | None = None,
        api_key: str | None = None,
    ) -> None:
        super().__init__(
            timeout=timeout, retry=retry, breaker=breaker, answer_cache=answer_cache, verify_keys=verify_keys
        )
        if (url is None) == (transport is None):
            raise InvalidInputError(
                "url", "exactly one of url and transport", {"url": url, "transport": transport}
            )
        self.transport: AsyncTransport = (
            transport if transport is not None else AsyncHTTPTransport(str(url), api_key=api_key)
        )

    def __repr__(self) -> str:
        return f"AsyncClient({self.transport!r}, timeout={self.timeout})"

    async def scenarios(self) -> ScenarioList:
        return await self._send(*self._build_scenarios())

    async def describe(self, scenario: str) -> ScenarioDescription:
        return await self._send(*self._build_describe(scenario))

    async def safe_actions(
        self, scenario: str, board: ArrayLike, *, witness: bool = False
    ) -> SafeActionsResponse:
        return await self._send(*self._build_safe_actions(scenario, board, witness))

    async def is_safe(
        self, scenario: str, board: ArrayLike, action: int, *, witness: bool = False
    ) -> IsSafeResponse:
        return await self._send(*self._build_is_safe(scenario, board, action, witness))

    async def safe_actions_state(
        self,
        scenario: str,
        state: CarRacingState | dict[str, Any],
        *,
        witness: bool = False,
        plan: Sequence[int] | None = None,
    ) -> SafeActionsResponse:
        return await self._send(*self._build_safe_actions_state(scenario, state, witness, plan))

    async def is_safe_state(
        self,
        scenario: str,
        state: CarRacingState | dict[str, Any],
        action: int,
        *,
        witness: bool = False,
        plan: Sequence[int] | None = None,
    ) -> IsSafeResponse:
        return await self._send(*self._build_is_safe_state(scenario, state, action, witness, plan))

    async def safe_actions_batch(
        self, scenario: str, boards: ArrayLike, *, witness: bool = False
    ) -> SafeActionsBatchResponse:
        return await self._send(*self._build_safe_actions_batch(scenario, boards, witness))

    async def safe_masks(self, scenario: str, boards: ArrayLike, *, with_next: bool = False) -> SafeMasks:
        query = self._plan_safe_masks(scenario, boards, with_next)
        while True:
            if query.answer is not None:
                return query.answer
            answer = query.finish(await self._send(*query.parts()))
            if answer is not None:
                return answer
            query = query.again()

    async def is_safe_batch(
        self, scenario: str, boards: ArrayLike, actions: Sequence[int] | ArrayLike
    ) -> IsSafeBatchResponse:
        return await self._send(*self._build_is_safe_batch(scenario, boards, actions))

    async def aclose(self) -> None:
        await self.transport.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def _send(self, request: Request, read: Callable[[Response], T]) -> T:
        attempt = 1
        while True:
            if self.breaker is not None:
                self.breaker.before()
            try:
                response = await self.transport.handle_async(request, self.timeout)
                result = read(self._verified(request, response))
            except ClientError as error:
                await asyncio.sleep(self._settle(error, attempt))
                attempt += 1
                continue
            if self.breaker is not None:
                self.breaker.succeeded()
            return result

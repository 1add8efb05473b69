"""The four query operations, from payload bytes to answer bytes, shared by HTTP and zenoh.

An adapter calls :func:`prepare` with the operation, the body and its media type; it gets a
:class:`Prepared` whose ``answer`` is ready when the state is in the graph (``blocking`` False),
or must be run off the event loop / callback thread (``blocking`` True: a state is expanded).
Both adapters send the same bytes, and errors are the same typed exceptions. Before all that,
both ask the registry's :class:`ReplyCache`: a single query whose exact bytes were answered
before, from the graph, is answered again without being parsed.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import suppress
from functools import partial
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from forethought.server.errors import (
    BatchTooLargeError,
    MalformedRequestError,
    UnknownOperationError,
    UnsupportedEncodingError,
)
from forethought.server.runtime import Answer, MaskBatch, ScenarioRuntime
from forethought.server.simulator_runtime import SimulatorRuntime
from forethought_client.wire import (
    BOARDS_MEDIA_TYPE,
    JSON_MEDIA_TYPE,
    MASKS_MEDIA_TYPE,
    NEXT_BOARDS_MEDIA_TYPE,
    NEXT_MASKS_MEDIA_TYPE,
    SOURCES,
    IsSafeBatchRequest,
    IsSafeRequest,
    SafeActionsBatchRequest,
    SafeActionsRequest,
    WireFormatError,
    decode_boards,
    encode_masks,
    encode_masks_next,
)

QUERY_OPERATIONS = ("safe-actions", "is-safe", "safe-actions/batch", "is-safe/batch")
_SINGLE = frozenset({"safe-actions", "is-safe"})
MAX_REMEMBERED_BODY = 4096
"""Request bodies longer than this are not kept as reply-cache keys."""

# zenoh's default encoding (no encoding set) and the usual JSON spellings all mean JSON here.
_JSON_TYPES = frozenset({"application/json", "text/json", "zenoh/bytes", "zenoh/string", ""})


Reply = Answer
"""An answer's bytes, media type, and what metrics count about it."""


class Prepared(NamedTuple):
    """A decoded request: ``answer`` now, or ``finish()`` (blocking) when ``answer`` is None."""

    answer: Reply | None
    finish: Callable[[], Reply]


class ReplyCache:
    """Replies already sent for single queries on graph states, by the request's exact bytes.

    An agent asks about the same states again and again with the same serializer, so
    (scenario, operation, media type, body) is a key as good as the parsed request; a hit skips
    the scenario lookup, the parse and the graph lookup. Only answers that cannot change are
    kept (states of the graph, not expansions), and all are dropped when a scenario is
    registered, replaced or removed (``generation``).

    Args:
        generation: returns a number that changes whenever the scenarios do.
        capacity: replies kept (first in, first out).
    """

    def __init__(self, generation: Callable[[], int], capacity: int) -> None:
        self._generation = generation
        self._seen = generation()
        self._replies: dict[tuple[str, str, str | None, bytes], Reply] = {}
        self.capacity = capacity

    def get(self, scenario: str, operation: str, media_type: str | None, body: bytes) -> Reply | None:
        if self._generation() != self._seen:
            self._seen = self._generation()
            self._replies = {}
        return self._replies.get((scenario, operation, media_type, body))

    @property
    def generation(self) -> int:
        """Read it before answering, and pass it to :meth:`put` with the answer."""
        return self._generation()

    def put(
        self,
        scenario: str,
        operation: str,
        media_type: str | None,
        body: bytes,
        reply: Reply,
        generation: int,
    ) -> None:
        """Keep ``reply`` unless the scenarios changed since ``generation`` was read."""
        if operation not in _SINGLE or len(body) > MAX_REMEMBERED_BODY or reply.by_source.keys() != {"graph"}:
            return
        if generation != self._generation():  # answered by a runtime that may be gone
            return
        replies = self._replies
        if len(replies) >= self.capacity:
            # The oldest goes; another thread may have taken it (or be adding one) meanwhile.
            with suppress(KeyError, StopIteration, RuntimeError):
                del replies[next(iter(replies))]
        replies[(scenario, operation, media_type, body)] = reply


def media_kind(media_type: str | None, binary_ok: bool) -> str:
    """ "json", "binary" or "binary-next" for a request's media type, or UnsupportedEncodingError."""
    base = (media_type or "").split(";", 1)[0].strip().lower()
    if base in _JSON_TYPES or base.endswith("+json"):
        return "json"
    if binary_ok and base == BOARDS_MEDIA_TYPE:
        return "binary"
    if binary_ok and base == NEXT_BOARDS_MEDIA_TYPE:
        return "binary-next"
    accepted = [JSON_MEDIA_TYPE, *([BOARDS_MEDIA_TYPE, NEXT_BOARDS_MEDIA_TYPE] if binary_ok else [])]
    raise UnsupportedEncodingError(
        f"unsupported media type {media_type!r}; this operation accepts {accepted}"
    )


def _by_source(codes: NDArray[np.uint8]) -> dict[str, int]:
    counts = np.bincount(codes, minlength=len(SOURCES)).tolist()
    return {name: n for name, n in zip(SOURCES, counts, strict=True) if n}


def _check_batch_size(count: int, max_batch: int) -> None:
    if count > max_batch:
        raise BatchTooLargeError(f"{count} states in one batch; the limit is {max_batch}")


def _decode_binary(body: bytes, max_batch: int) -> NDArray[np.uint8]:
    try:
        return decode_boards(body)
    except WireFormatError as exc:
        raise MalformedRequestError(str(exc)) from exc


def _mask_reply(runtime: ScenarioRuntime, batch: MaskBatch, binary: bool) -> Reply:
    n_safe = runtime.count_safe(batch)
    total = batch.masks.size
    payload = encode_masks(batch.masks, batch.sources) if binary else runtime.masks_json(batch)
    media = MASKS_MEDIA_TYPE if binary else JSON_MEDIA_TYPE
    return Reply(payload, media, _by_source(batch.sources), n_safe, total - n_safe)


def prepare(
    runtime: ScenarioRuntime | SimulatorRuntime,
    operation: str,
    body: bytes,
    media_type: str | None,
    max_batch: int,
) -> Prepared:
    """Decode ``body`` for ``operation`` and answer it if that needs no expansion.

    Raises:
        UnknownOperationError, UnsupportedEncodingError, MalformedRequestError,
        BatchTooLargeError, pydantic.ValidationError, InvalidInputError (and its subclasses).
    """
    if not body:
        raise MalformedRequestError(
            f"{operation}: the request has no body; send it as JSON (or binary boards)"
        )
    if isinstance(runtime, SimulatorRuntime):  # the query carries a simulator state
        media_kind(media_type, binary_ok=False)
        simulated = runtime.prepare(operation, body)
        return Prepared(simulated.answer, simulated.finish)
    if operation in _SINGLE:
        media_kind(media_type, binary_ok=False)
        if operation == "safe-actions":
            single = SafeActionsRequest.model_validate_json(body)
            found = runtime.safe_actions_cached(single.board, single.witness)
            finish: Callable[[], Reply] = partial(runtime.safe_actions, single.board, single.witness)
        else:
            one = IsSafeRequest.model_validate_json(body)
            found = runtime.is_safe_cached(one.board, one.action, one.witness)
            finish = partial(runtime.is_safe, one.board, one.action, one.witness)
        return Prepared(found, finish)
    if operation == "safe-actions/batch":
        return _prepare_masks(runtime, body, media_type, max_batch)
    if operation == "is-safe/batch":
        media_kind(media_type, binary_ok=False)
        many = IsSafeBatchRequest.model_validate_json(body)
        _check_batch_size(len(many.boards), max_batch)
        boards = runtime.check_boards(many.boards)

        def judge() -> Reply:
            payload, sources, n_safe = runtime.is_safe_batch(boards, many.actions)
            return Reply(payload, JSON_MEDIA_TYPE, _by_source(sources), n_safe, len(boards) - n_safe)

        return Prepared(judge() if np.all(runtime.nodes_of(boards) >= 0) else None, judge)
    raise UnknownOperationError(f"no operation {operation!r}; operations: {list(QUERY_OPERATIONS)}")


def _next_reply(runtime: ScenarioRuntime, boards: NDArray[np.uint8], in_graph: bool) -> Reply:
    verdicts = runtime.verdict_arrays(boards, in_graph)
    codes = np.array([SOURCES.index(s) for s in verdicts.sources], dtype=np.uint8)
    payload = encode_masks_next(verdicts.safe_masks, codes, verdicts.has_next, verdicts.next_boards)
    n_safe = int(np.count_nonzero(verdicts.safe_masks))
    return Reply(payload, NEXT_MASKS_MEDIA_TYPE, _by_source(codes), n_safe, verdicts.safe_masks.size - n_safe)


def _prepare_masks(runtime: ScenarioRuntime, body: bytes, media_type: str | None, max_batch: int) -> Prepared:
    kind = media_kind(media_type, binary_ok=True)
    if kind == "binary-next":
        raw = _decode_binary(body, max_batch)
        _check_batch_size(len(raw), max_batch)
        joined = runtime.masks_next_cached(raw)  # every board a graph state: rows joined
        if joined is not None:
            return Prepared(joined, lambda: joined)
        boards = runtime.check_boards(raw)
        if np.all(runtime.nodes_of(boards) >= 0):
            done = _next_reply(runtime, boards, in_graph=True)
            return Prepared(done, lambda: done)
        return Prepared(None, partial(_next_reply, runtime, boards, False))
    binary = kind == "binary"
    if binary:
        raw = _decode_binary(body, max_batch)
        _check_batch_size(len(raw), max_batch)
        boards = runtime.check_boards(raw)
        detail, witness = "mask", False
    else:
        request = SafeActionsBatchRequest.model_validate_json(body)
        _check_batch_size(len(request.boards), max_batch)
        boards = runtime.check_boards(request.boards)
        detail, witness = request.detail, request.witness
    batch = runtime.masks_cached(boards)
    if detail == "full":

        def full() -> Reply:
            done = runtime.complete(boards, batch)
            states = runtime.states_full(boards, witness)
            reply = _mask_reply(runtime, done, False)
            return Reply(
                runtime.masks_json(done, states),
                JSON_MEDIA_TYPE,
                reply.by_source,
                reply.n_safe,
                reply.n_unsafe,
            )

        return Prepared(None, full)
    if len(batch.pending):
        return Prepared(None, lambda: _mask_reply(runtime, runtime.complete(boards, batch), binary))
    done = _mask_reply(runtime, batch, binary)
    return Prepared(done, lambda: done)

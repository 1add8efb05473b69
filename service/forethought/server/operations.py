"""The query path: a request's bytes to the reply's bytes, the same for HTTP and zenoh.

An adapter calls :func:`answer` with the scenario, the operation, the body and its media type.
It gets a :class:`~forethought.server.encoding.Reply`, ready to send, when the answer needs no
expansion and no scenario rebuild; otherwise a :data:`Pending` function that produces the reply
and must run off the adapter's event loop or callback thread. A pending answer is admitted
first for the query's client (:mod:`~forethought.server.admission`: a 429 past the client's
concurrency limit) and runs within the expansion budget its ticket holds. Either way the reply
cache, the scenario's runtime and the metrics are taken care of here; errors are the typed
exceptions the adapters turn into problem details.

Signing happens here too (:mod:`~forethought.server.signing`), so both adapters send the same
signature for the same question. Decoding happens here (:func:`prepare`); the bytes sent come from
:mod:`~forethought.server.encoding`; verdicts from the scenario's runtime.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from forethought.oracle import ExpansionBudget
from forethought.server import encoding
from forethought.server.admission import Admission
from forethought.server.encoding import Reply
from forethought.server.errors import (
    BatchTooLargeError,
    MalformedRequestError,
    PayloadTooLargeError,
    UnknownOperationError,
    UnsupportedEncodingError,
)
from forethought.server.registry import ScenarioRegistry
from forethought.server.runtime import ScenarioRuntime
from forethought.server.signing import ReplySigner
from forethought.server.simulator_runtime import SimulatorRuntime
from forethought_client.wire import (
    BOARDS_MEDIA_TYPE,
    JSON_MEDIA_TYPE,
    NEXT_BOARDS_MEDIA_TYPE,
    IsSafeBatchRequest,
    IsSafeRequest,
    SafeActionsBatchRequest,
    SafeActionsRequest,
    WireFormatError,
    decode_boards,
)

__all__ = ["QUERY_OPERATIONS", "Pending", "Work", "answer", "media_kind", "prepare"]

QUERY_OPERATIONS = ("safe-actions", "is-safe", "safe-actions/batch", "is-safe/batch")
SINGLE_OPERATIONS = frozenset({"safe-actions", "is-safe"})
"""The operations whose replies the reply cache keeps."""

Pending = Callable[[], Reply]
"""The rest of an answer that expands states or rebuilds a scenario: run it off the loop."""

Work = Callable[[ExpansionBudget | None], Reply]
"""What :func:`prepare` leaves to do, within an expansion budget (None: unbounded)."""

# zenoh's default encoding (no encoding set) and the usual JSON spellings all mean JSON here.
_JSON_TYPES = frozenset({"application/json", "text/json", "zenoh/bytes", "zenoh/string", ""})


def answer(
    registry: ScenarioRegistry,
    scenario: str,
    operation: str,
    body: bytes,
    media_type: str | None,
    *,
    client: str,
    admission: Admission,
    verdicts: str | None = None,
    signer: ReplySigner | None = None,
) -> Reply | Pending:
    """Answer one query: the reply now, or the :data:`Pending` work that makes it.

    A single query whose exact bytes were answered from the graph before comes from the reply
    cache without being parsed. Every reply, now or pending, is counted in the metrics. Pending
    work is admitted for ``client`` by ``admission`` before it is returned; run it exactly once
    (it releases its ticket). With a ``signer``, every reply is signed for this question and the
    ``verdicts`` digest the adapter names with it (a cached reply keeps its signature).

    Raises:
        UnknownScenarioError, UnknownOperationError, UnsupportedEncodingError,
        MalformedRequestError, PayloadTooLargeError, BatchTooLargeError, TooManyRequestsError,
        pydantic.ValidationError, InvalidInputError (and its subclasses); a pending function
        raises these too, and ScenarioNotReadyError.
    """
    replies = registry.replies
    generation = replies.generation  # read before answering: a reply is kept only if it held
    seen = replies.get(scenario, operation, media_type, body)
    if seen is not None:
        if signer is not None:
            seen = signer.signed(scenario, operation, body, seen, verdicts)
        return _counted(registry, scenario, seen)
    limit = registry.settings.max_body_bytes
    if len(body) > limit:
        raise PayloadTooLargeError(f"the body is over the limit of {limit} bytes")

    def done(reply: Reply) -> Reply:
        if signer is not None:  # before the cache keeps it: a hit is sent signed as it is
            reply = signer.sign(scenario, operation, body, reply, verdicts)
        if operation in SINGLE_OPERATIONS:
            replies.put(scenario, operation, media_type, body, reply, generation)
        return _counted(registry, scenario, reply)

    max_batch = registry.settings.max_batch
    runtime = registry.cached_runtime(registry.entry(scenario))
    work: Work
    if runtime is None:  # evicted or not ready: the registry rebuilds it or says why, off the loop

        def work(budget: ExpansionBudget | None) -> Reply:
            return _now(prepare(registry.runtime(scenario), operation, body, media_type, max_batch), budget)

    else:
        prepared = prepare(runtime, operation, body, media_type, max_batch)
        if isinstance(prepared, Reply):
            return done(prepared)
        work = prepared
    ticket = admission.admit(client)

    def pending() -> Reply:
        with ticket as budget:
            return done(work(budget))

    return pending


def _now(prepared: Reply | Work, budget: ExpansionBudget | None) -> Reply:
    return prepared if isinstance(prepared, Reply) else prepared(budget)


def _counted(registry: ScenarioRegistry, scenario: str, reply: Reply) -> Reply:
    registry.metrics.count(scenario, reply.by_source, reply.n_safe, reply.n_unsafe)
    return reply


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


def prepare(
    runtime: ScenarioRuntime | SimulatorRuntime,
    operation: str,
    body: bytes,
    media_type: str | None,
    max_batch: int,
) -> Reply | Work:
    """Decode ``body`` for ``operation`` (errors now) and answer it if that needs no expansion;
    else the :data:`Work` left to do.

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
        if isinstance(simulated, Reply):
            return simulated
        return lambda budget: simulated()  # bounded by the scenario's own rollout limits
    if operation == "safe-actions":
        media_kind(media_type, binary_ok=False)
        single = SafeActionsRequest.model_validate_json(body)
        node, key = runtime.locate(single.board)
        if node is not None:
            return runtime.state_reply(node, single.witness, key)
        return lambda budget: runtime.safe_actions(single.board, single.witness, budget)
    if operation == "is-safe":
        media_kind(media_type, binary_ok=False)
        one = IsSafeRequest.model_validate_json(body)
        runtime.check_action(one.action)
        node, key = runtime.locate(one.board)
        if node is not None:
            return runtime.action_reply(node, one.action, one.witness, key)
        return lambda budget: runtime.is_safe(one.board, one.action, one.witness, budget)
    if operation == "safe-actions/batch":
        return _prepare_masks(runtime, body, media_type, max_batch)
    if operation == "is-safe/batch":
        media_kind(media_type, binary_ok=False)
        many = IsSafeBatchRequest.model_validate_json(body)
        _check_batch_size(len(many.boards), max_batch)
        boards = runtime.check_boards(many.boards)
        actions = runtime.check_actions(many.actions)
        nodes = runtime.node_ids(boards)
        if np.all(nodes >= 0):
            return runtime.is_safe_batch(boards, nodes, actions)
        return lambda budget: runtime.is_safe_batch(boards, nodes, actions, budget)
    raise UnknownOperationError(f"no operation {operation!r}; operations: {list(QUERY_OPERATIONS)}")


def _check_batch_size(count: int, max_batch: int) -> None:
    if count > max_batch:
        raise BatchTooLargeError(f"{count} states in one batch; the limit is {max_batch}")


def _decode_boards(body: bytes, max_batch: int) -> NDArray[np.uint8]:
    """Binary boards (FTB1), the batch's size checked against ``max_batch``."""
    try:
        boards = decode_boards(body)
    except WireFormatError as exc:
        raise MalformedRequestError(str(exc)) from exc
    _check_batch_size(len(boards), max_batch)
    return boards


def _prepare_masks(
    runtime: ScenarioRuntime, body: bytes, media_type: str | None, max_batch: int
) -> Reply | Work:
    kind = media_kind(media_type, binary_ok=True)
    detail, witness = "mask", False
    if kind == "json":
        request = SafeActionsBatchRequest.model_validate_json(body)
        _check_batch_size(len(request.boards), max_batch)
        boards = runtime.check_boards(request.boards)
        detail, witness = request.detail, request.witness
    else:
        raw = _decode_boards(body, max_batch)
        if kind == "binary-next":  # a batch of graph states: each node's kept row, joined
            joined = runtime.masks_next_joined(raw)
            if joined is not None:
                return joined
        boards = runtime.check_boards(raw)
    nodes = runtime.node_ids(boards)
    if detail == "full":  # every state's whole answer: always off the loop

        def full(budget: ExpansionBudget | None) -> Reply:
            return encoding.masks_json(runtime.name, *runtime.states(boards, nodes, witness, budget))

        return full
    if kind == "binary-next":

        def make(budget: ExpansionBudget | None) -> Reply:
            return encoding.masks_next(runtime.verdict_arrays(boards, nodes, budget))

    elif kind == "binary":

        def make(budget: ExpansionBudget | None) -> Reply:
            return encoding.masks_binary(*runtime.masks(boards, nodes, budget))

    else:

        def make(budget: ExpansionBudget | None) -> Reply:
            return encoding.masks_json(runtime.name, *runtime.masks(boards, nodes, budget))

    return make(None) if np.all(nodes >= 0) else make

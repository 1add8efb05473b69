"""A query's bytes decoded and checked, answered at once when the graph holds every state.

:func:`prepare` is the part of the query path that needs only a scenario's runtime: it decodes the
body for the operation (typed errors now), answers from the graph when it can, and otherwise
returns the :data:`Work` left to do (expansions within a budget). The service's process runs it
(:mod:`~forethought.server.operations`) and so does the expansion worker
(:mod:`~forethought.server.expansion_worker`) on its copy of the runtime, so both make the same
bytes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from forethought.oracle import ExpansionBudget
from forethought.server import encoding
from forethought.server.encoding import Reply
from forethought.server.errors import (
    BatchTooLargeError,
    MalformedRequestError,
    UnknownOperationError,
    UnsupportedEncodingError,
)
from forethought.server.runtime import ScenarioRuntime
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

__all__ = ["QUERY_OPERATIONS", "Work", "media_kind", "prepare"]

QUERY_OPERATIONS = ("safe-actions", "is-safe", "safe-actions/batch", "is-safe/batch")

Work = Callable[[ExpansionBudget | None], Reply]
"""What :func:`prepare` leaves to do, within an expansion budget (None: unbounded)."""

# zenoh's default encoding (no encoding set) and the usual JSON spellings all mean JSON here.
_JSON_TYPES = frozenset({"application/json", "text/json", "zenoh/bytes", "zenoh/string", ""})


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

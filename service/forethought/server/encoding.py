"""Every answer's bytes: the oracle's verdicts turned into reply payloads, for every format.

The one place that knows the reply encodings: JSON (the wire's response models, or assembled
from encoded parts where that is the same bytes, faster) and the binary batches (FTM1 masks,
FTN1 masks-next). Each function returns a :class:`Reply`: the bytes, their media type, and what
the metrics count about it. Both adapters send a reply's bytes as they are.
"""

from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from forethought.oracle import ActionJudgement, BatchVerdicts, StateVerdict
from forethought.verdicts.verdicts import Reason
from forethought_client.wire import (
    JSON_MEDIA_TYPE,
    MASKS_MEDIA_TYPE,
    NEXT_MASKS_MEDIA_TYPE,
    SOURCES,
    ActionVerdict,
    IsSafeResponse,
    SafeActionsResponse,
    encode_masks,
    encode_masks_next,
    join_masks_next,
)

SOURCE_CODE = {name: code for code, name in enumerate(SOURCES)}
"""A verdict's source (graph, expanded, unknown) -> its code in the binary encodings."""

_REASON_NAMES = [r.name.lower() for r in sorted(Reason, key=int)]  # the names are wire.Reason's


class Reply(NamedTuple):
    """An encoded answer and what metrics need to know about it."""

    payload: bytes
    media_type: str
    by_source: dict[str, int]
    """States answered, by where their verdicts came from (graph, expanded, unknown)."""
    n_safe: int
    n_unsafe: int
    signature: str | None = None
    """``<key id>:<hex>`` once signed (:mod:`~forethought.server.signing`); kept by the reply cache."""
    signed_verdicts: str | None = None
    """The verdicts digest the signature was made under (a hit under another is signed again)."""


def by_source(codes: NDArray[np.uint8]) -> dict[str, int]:
    """Counts of (B,) source codes by source name, the names that occur only."""
    counts = np.bincount(codes, minlength=len(SOURCES)).tolist()
    return {name: n for name, n in zip(SOURCES, counts, strict=True) if n}


# -- single states ---------------------------------------------------------------------------------
def action_model(judgement: ActionJudgement) -> ActionVerdict:
    """The wire form of the oracle's verdict on one action."""
    return ActionVerdict(
        action=judgement.action,
        safe=judgement.safe,
        reason=judgement.reason.name.lower(),  # type: ignore[arg-type]  # the names are wire.Reason
        next_board=None if judgement.next_board is None else judgement.next_board.tolist(),
        reward=judgement.reward,
        terminated=judgement.terminated,
        confidence=judgement.confidence,
        witness=judgement.witness,
    )


def response_reply(response: SafeActionsResponse | IsSafeResponse) -> Reply:
    """A single query's response model as a reply (graph and simulator scenarios alike)."""
    payload = response.model_dump_json().encode()
    if isinstance(response, SafeActionsResponse):
        n_safe = sum(response.safe_mask)
        n_unsafe = len(response.safe_mask) - n_safe
    else:
        n_safe = int(response.verdict.safe)
        n_unsafe = 1 - n_safe
    return Reply(payload, JSON_MEDIA_TYPE, {response.source: 1}, n_safe, n_unsafe)


def state_reply(scenario: str, verdict: StateVerdict) -> Reply:
    """A SafeActionsResponse: the oracle's verdicts on every action in one state."""
    response = SafeActionsResponse(
        scenario=scenario,
        source=verdict.source,
        safe_mask=verdict.safe_mask.tolist(),
        actions=[action_model(a) for a in verdict.actions],
    )
    return response_reply(response)


def action_reply(scenario: str, verdict: StateVerdict, action: int) -> Reply:
    """An IsSafeResponse: the verdict on ``action`` of the oracle's verdicts on one state."""
    response = IsSafeResponse(
        scenario=scenario, source=verdict.source, verdict=action_model(verdict.actions[action])
    )
    return response_reply(response)


# -- batches ----------------------------------------------------------------------------------------
def _mask_counts(masks: NDArray[np.int8]) -> tuple[int, int]:
    n_safe = int(np.count_nonzero(masks))
    return n_safe, masks.size - n_safe


def masks_binary(masks: NDArray[np.int8], sources: NDArray[np.uint8]) -> Reply:
    """FTM1: (B, A) int8 masks and (B,) uint8 source codes."""
    return Reply(encode_masks(masks, sources), MASKS_MEDIA_TYPE, by_source(sources), *_mask_counts(masks))


def masks_json(
    scenario: str, masks: NDArray[np.int8], sources: NDArray[np.uint8], states: list[Reply] | None = None
) -> Reply:
    """A SafeActionsBatchResponse; ``states``: each board's safe-actions reply (detail "full")."""
    # Joined from encoded parts: the same bytes as the response model's, without building one.
    parts = [
        b'{"scenario":',
        json.dumps(scenario).encode(),
        b',"safe_masks":',
        json.dumps(masks.tolist(), separators=(",", ":")).encode(),
        b',"sources":',
        json.dumps([SOURCES[c] for c in sources.tolist()], separators=(",", ":")).encode(),
    ]
    if states is not None:
        parts += [b',"states":[', b",".join(s.payload for s in states), b"]"]
    parts.append(b"}")
    return Reply(b"".join(parts), JSON_MEDIA_TYPE, by_source(sources), *_mask_counts(masks))


def masks_next(verdicts: BatchVerdicts) -> Reply:
    """FTN1: masks, source codes, has-next flags and every action's imagined next board."""
    codes = np.array([SOURCE_CODE[s] for s in verdicts.sources], dtype=np.uint8)
    masks = verdicts.safe_masks
    payload = encode_masks_next(masks, codes, verdicts.has_next, verdicts.next_boards)
    return Reply(payload, NEXT_MASKS_MEDIA_TYPE, by_source(codes), *_mask_counts(masks))


NextRow = tuple[bytes, bytes, bytes]
"""One graph node's masks-next row, encoded: its (A,) mask, (A,) has-next flags, (A, H, W) next boards."""


def masks_next_joined(shape: tuple[int, int, int], rows: list[NextRow], n_safe: int) -> Reply:
    """FTN1 of graph nodes joined from their encoded rows: the same bytes as :func:`masks_next`
    of the stacked arrays. ``shape``: (A, H, W); ``n_safe``: the safe actions in all rows."""
    masks, flags, boards = zip(*rows, strict=True) if rows else ((), (), ())
    payload = join_masks_next(shape, list(masks), bytes(len(rows)), list(flags), list(boards))
    count = len(rows)
    sources = {"graph": count} if count else {}
    return Reply(payload, NEXT_MASKS_MEDIA_TYPE, sources, n_safe, count * shape[0] - n_safe)


def is_safe_batch_json(
    scenario: str, safe: NDArray[np.bool_], reasons: NDArray[np.int64], sources: NDArray[np.uint8]
) -> Reply:
    """An IsSafeBatchResponse: per board, whether its action is safe, the reason, the source."""
    body = {
        "scenario": scenario,
        "safe": safe.tolist(),
        "reasons": [_REASON_NAMES[r] for r in reasons.tolist()],
        "sources": [SOURCES[c] for c in sources.tolist()],
    }
    n_safe = int(np.count_nonzero(safe))
    payload = json.dumps(body, separators=(",", ":")).encode()
    return Reply(payload, JSON_MEDIA_TYPE, by_source(sources), n_safe, len(safe) - n_safe)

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

from forethought.oracle import ExpansionBudget
from forethought.server.admission import Admission
from forethought.server.encoding import Reply
from forethought.server.errors import PayloadTooLargeError
from forethought.server.preparation import QUERY_OPERATIONS, Work, media_kind, prepare
from forethought.server.registry import ScenarioRegistry
from forethought.server.runtime import ScenarioRuntime
from forethought.server.signing import ReplySigner
from forethought.server.simulator_runtime import SimulatorRuntime

__all__ = ["QUERY_OPERATIONS", "Pending", "answer", "media_kind"]

SINGLE_OPERATIONS = frozenset({"safe-actions", "is-safe"})
"""The operations whose replies the reply cache keeps."""

Pending = Callable[[], Reply]
"""The rest of an answer that expands states or rebuilds a scenario: run it off the loop."""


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
            rebuilt = registry.runtime(scenario)
            prepared = prepare(rebuilt, operation, body, media_type, max_batch)
            if isinstance(prepared, Reply):
                return prepared
            return _elsewhere(registry, rebuilt, prepared, operation, body, media_type)(budget)

    else:
        prepared = prepare(runtime, operation, body, media_type, max_batch)
        if isinstance(prepared, Reply):
            return done(prepared)
        work = _elsewhere(registry, runtime, prepared, operation, body, media_type)
    ticket = admission.admit(client)

    def pending() -> Reply:
        with ticket as budget:
            return done(work(budget))

    return pending


def _elsewhere(
    registry: ScenarioRegistry,
    runtime: ScenarioRuntime | SimulatorRuntime,
    work: Work,
    operation: str,
    body: bytes,
    media_type: str | None,
) -> Work:
    """``work`` as the expansion worker runs it, when the service has one and the runtime is a
    graph's (a simulator's rollouts stay here: its own limits bound them)."""
    worker = registry.expansions
    if worker is None or not isinstance(runtime, ScenarioRuntime):
        return work
    max_batch = registry.settings.max_batch

    def remote(budget: ExpansionBudget | None) -> Reply:
        return worker.answer(runtime, operation, body, media_type, max_batch, budget)

    return remote


def _counted(registry: ScenarioRegistry, scenario: str, reply: Reply) -> Reply:
    registry.metrics.count(scenario, reply.by_source, reply.n_safe, reply.n_unsafe)
    return reply

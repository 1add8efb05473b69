"""Per-client admission: how much work off the adapters' threads one client may cause.

A query the graph answers costs microseconds and is never held back. A query that needs work
off the adapters' threads (states expanded on demand, a scenario reloaded) is admitted here
first, for its *client*: the HTTP peer's host, or on zenoh the querier's source id when it sends
one (``zenoh:<zid>``) and ``zenoh`` for every querier that sends none (zenoh shows no peer
address to a queryable, and a source id is what the querier says it is). Two limits per client:

* **Concurrency**: at most ``client_max_pending`` such queries in progress; one more raises
  :class:`~forethought.server.errors.TooManyRequestsError` (429 with ``Retry-After``).
* **Expansion time**: a token bucket of ``client_expansion_seconds`` seconds, refilled at
  ``client_expansion_rate`` seconds per second. An admitted query reserves
  ``min(expansion_budget_seconds, what the bucket holds)`` as its
  :class:`~forethought.oracle.ExpansionBudget` and gives back what it did not spend (the last
  expansion may overrun its reservation; the overrun is taken from the bucket too, which may
  go below zero until it refills). An empty bucket is not an error: the query is answered, its
  states outside the graph ``unknown``.

So one client's expansions take at most ``client_expansion_seconds`` plus ``client_expansion_rate``
seconds per second of wall time, whatever it sends, and one query's at most
``expansion_budget_seconds`` plus one expansion.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType

from forethought.oracle import ExpansionBudget
from forethought.server.errors import TooManyRequestsError
from forethought.server.settings import ServiceSettings

__all__ = ["Admission", "Ticket"]

_PRUNE_AT = 4096
"""Clients remembered before idle ones (nothing in progress, bucket full) are dropped; a dropped
client is the same as a new one, so dropping changes no answer. What stays is the clients seen
in the last ``client_expansion_seconds / client_expansion_rate`` seconds; each prune doubles the
mark over what it kept, so pruning costs O(1) per query on average."""


@dataclass
class _Client:
    tokens: float
    refilled_at: float
    pending: int = 0


class Ticket:
    """One admitted query: its expansion budget, released once (``with ticket:`` or
    :meth:`release`)."""

    def __init__(self, admission: Admission, client: str, budget: ExpansionBudget) -> None:
        self.client = client
        self.budget = budget
        self._admission = admission
        self._released = False

    def release(self) -> None:
        """Give back the unspent reservation and the concurrency slot (once; later calls do nothing)."""
        if not self._released:
            self._released = True
            self._admission._release(self)

    def __enter__(self) -> ExpansionBudget:
        return self.budget

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.release()


class Admission:
    """The per-client limits of one adapter (thread-safe).

    Args:
        settings: ``expansion_budget_nodes``, ``expansion_budget_seconds``,
            ``client_expansion_seconds``, ``client_expansion_rate``, ``client_max_pending``.
        clock: monotonic seconds (tests pass their own).
    """

    retry_after = 1
    """Seconds a refused client is told to wait (``Retry-After``)."""

    def __init__(self, settings: ServiceSettings, clock: Callable[[], float] = time.monotonic) -> None:
        self.request_nodes = settings.expansion_budget_nodes
        self.request_seconds = settings.expansion_budget_seconds
        self.capacity = settings.client_expansion_seconds
        self.rate = settings.client_expansion_rate
        self.max_pending = settings.client_max_pending
        self._clock = clock
        self._lock = threading.Lock()
        self._clients: dict[str, _Client] = {}
        self._prune_at = _PRUNE_AT

    def admit(self, client: str) -> Ticket:
        """A ticket for one query of ``client`` that needs work off the adapters' threads.

        Raises:
            TooManyRequestsError: ``client`` has ``client_max_pending`` queries in progress.
        """
        with self._lock:
            now = self._clock()
            state = self._clients.get(client)
            if state is None:
                if len(self._clients) >= self._prune_at:
                    self._forget_idle(now)
                state = self._clients[client] = _Client(self.capacity, now)
            else:
                self._refill(state, now)
            if state.pending >= self.max_pending:
                raise TooManyRequestsError(
                    f"{state.pending} queries of this client that expand states are in progress; "
                    f"the limit is {self.max_pending}; retry after {self.retry_after} s",
                    retry_after=self.retry_after,
                )
            state.pending += 1
            reserved = max(0.0, min(self.request_seconds, state.tokens))
            state.tokens -= reserved
        return Ticket(self, client, ExpansionBudget(self.request_nodes, reserved))

    def pending(self, client: str) -> int:
        """Queries of ``client`` in progress."""
        with self._lock:
            state = self._clients.get(client)
            return state.pending if state is not None else 0

    def tokens(self, client: str) -> float:
        """Expansion seconds in ``client``'s bucket now."""
        with self._lock:
            state = self._clients.get(client)
            if state is None:
                return self.capacity
            self._refill(state, self._clock())
            return state.tokens

    def _release(self, ticket: Ticket) -> None:
        budget = ticket.budget
        with self._lock:
            state = self._clients.get(ticket.client)
            if state is None:  # cannot happen: a client with a query in progress is never dropped
                return
            self._refill(state, self._clock())
            state.pending -= 1
            state.tokens = min(self.capacity, state.tokens + budget.seconds - budget.spent_seconds)

    def _refill(self, state: _Client, now: float) -> None:
        state.tokens = min(self.capacity, state.tokens + self.rate * (now - state.refilled_at))
        state.refilled_at = now

    def _forget_idle(self, now: float) -> None:
        for name, state in list(self._clients.items()):
            self._refill(state, now)
            if state.pending == 0 and state.tokens >= self.capacity:
                del self._clients[name]
        self._prune_at = max(_PRUNE_AT, 2 * len(self._clients))

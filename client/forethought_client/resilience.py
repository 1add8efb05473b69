"""Retries with backoff, and a circuit breaker, for the client's idempotent queries.

Every query (is-safe, safe-actions, their batches, descriptions) is idempotent, so a query that
got no answer may go again. :class:`Retry` says how often and how long to wait; it retries
transport errors (no answer) and 503s (a scenario still loading), never a 4xx problem (the
request is wrong) nor another 5xx (the same query would fail the same way).

:class:`CircuitBreaker` keeps a dead service from costing a timeout per step: after
``failure_threshold`` failed queries in a row it *opens* and every query fails at once with
:class:`~forethought_client.errors.CircuitOpenError`; ``reset_after`` seconds later it lets one
trial query through (*half-open*): an answer closes it again, a failure reopens it.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from forethought_client.errors import (
    CircuitOpenError,
    ClientError,
    InvalidInputError,
    ProtocolError,
    ServerError,
    TransportError,
)

__all__ = ["CircuitBreaker", "Retry", "counts_as_outage", "is_retryable"]

BreakerState = Literal["closed", "open", "half_open"]


def is_retryable(error: ClientError) -> bool:
    """Whether the same query may succeed if sent again: no answer, or a 503."""
    if isinstance(error, CircuitOpenError):
        return False
    return isinstance(error, TransportError) or (isinstance(error, ServerError) and error.status == 503)


def counts_as_outage(error: ClientError) -> bool:
    """Whether an error says the service is failing (what the breaker and failure policies count):
    no answer, a garbled answer, or a 5xx. A 4xx is the caller's mistake, not an outage."""
    return isinstance(error, TransportError | ProtocolError | ServerError)


def _positive(name: str, value: float, allow_zero: bool = True) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or value < 0
        or (value == 0 and not allow_zero)
    ):
        raise InvalidInputError(name, "a non-negative number" if allow_zero else "a positive number", value)
    return float(value)


@dataclass(frozen=True)
class Retry:
    """How a query that got no answer (or a 503) is sent again.

    Attributes:
        attempts: tries in all, the first included (1: never retry).
        backoff: seconds before the first retry; each later wait is ``multiplier`` times longer.
        multiplier: growth of the wait between retries.
        max_backoff: the longest wait.
        jitter: each wait is scaled by a random factor in [1 - jitter, 1 + jitter].

    The default waits 50, 100 and 200 ms (280 ms at least, with the jitter) before giving up:
    longer than a zenoh router takes to drop a SIGKILLed replica on 127.0.0.1 (60 to 90 ms,
    ``forethought bench failover``), so a query that the router sent to a replica that had just
    died is asked again once the router routes to another. (The zenoh transport also tries another
    replica at once, within the attempt, when it knows them from their tokens.)
    """

    attempts: int = 4
    backoff: float = 0.05
    multiplier: float = 2.0
    max_backoff: float = 0.5
    jitter: float = 0.2

    def __post_init__(self) -> None:
        if isinstance(self.attempts, bool) or not isinstance(self.attempts, int) or self.attempts < 1:
            raise InvalidInputError("attempts", "an int >= 1", self.attempts)
        _positive("backoff", self.backoff)
        _positive("max_backoff", self.max_backoff)
        if _positive("multiplier", self.multiplier) < 1:
            raise InvalidInputError("multiplier", "a number >= 1", self.multiplier)
        if not 0 <= _positive("jitter", self.jitter) <= 1:
            raise InvalidInputError("jitter", "a number in [0, 1]", self.jitter)

    def delay(self, retry: int) -> float:
        """Seconds to wait before retry number ``retry`` (1 for the first retry)."""
        base = min(self.backoff * self.multiplier ** (retry - 1), self.max_backoff)
        return base * random.uniform(1 - self.jitter, 1 + self.jitter)


NO_RETRY = Retry(attempts=1)
"""Send once; for probes and benchmarks."""


@dataclass
class CircuitBreaker:
    """Fail fast while the service is down; let one trial query through now and then.

    Attributes:
        failure_threshold: failed queries in a row (after their retries) that open the breaker.
        reset_after: seconds the breaker stays open before a trial query.
        clock: the time source (``time.monotonic``; tests pass a fake one).

    Thread-safe: the sync client may be shared by threads, and a half-open breaker lets exactly
    one of them try.
    """

    failure_threshold: int = 3
    reset_after: float = 1.0
    clock: Callable[[], float] = time.monotonic
    state: BreakerState = field(default="closed", init=False)
    failures: int = field(default=0, init=False)
    opened: int = field(default=0, init=False)
    """How often the breaker opened (outages seen)."""
    _opened_at: float = field(default=0.0, init=False, repr=False)
    _trial_running: bool = field(default=False, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def __post_init__(self) -> None:
        if (
            isinstance(self.failure_threshold, bool)
            or not isinstance(self.failure_threshold, int)
            or self.failure_threshold < 1
        ):
            raise InvalidInputError("failure_threshold", "an int >= 1", self.failure_threshold)
        _positive("reset_after", self.reset_after)

    def before(self) -> None:
        """Call before a query: returns if it may go, raises CircuitOpenError if not."""
        if self.state == "closed":  # the common case, read without the lock
            return
        with self._lock:
            if self.state == "closed":
                return
            now = self.clock()
            wait = self._opened_at + self.reset_after - now
            if self.state == "open" and wait <= 0:
                self.state = "half_open"
            if self.state == "half_open" and not self._trial_running:
                self._trial_running = True
                return
            raise CircuitOpenError(
                f"the service failed {self.failures} queries in a row; the circuit is open "
                f"(next trial in {max(wait, 0.0):.2f} s)",
                retry_in=max(wait, 0.0),
            )

    def succeeded(self) -> None:
        """The query got an answer (a problem answer counts: the service is up)."""
        if self.state == "closed" and not self.failures:  # nothing to change
            return
        with self._lock:
            self.state = "closed"
            self.failures = 0
            self._trial_running = False

    def failed(self) -> None:
        """The query failed as an outage (see :func:`counts_as_outage`)."""
        with self._lock:
            self.failures += 1
            self._trial_running = False
            if self.state == "half_open" or self.failures >= self.failure_threshold:
                if self.state == "closed":
                    self.opened += 1
                self.state = "open"
                self._opened_at = self.clock()

    def reset(self) -> None:
        """Close the breaker by hand."""
        self.succeeded()

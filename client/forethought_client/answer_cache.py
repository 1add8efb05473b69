"""The client's memory of answers: a board's verdicts, kept so that it is not asked again.

A verdict on a board in a scenario's imagined graph is a pure function of the graph, of how it
is judged (the baselines, the bounds) and of the board, so a client may keep it. Every query reply
names the verdicts that answered it with a digest (the ``Forethought-Verdicts-Digest`` header over
HTTP, the attachment's ``verdicts`` field over zenoh, see :mod:`forethought_client.wire`), and
:class:`AnswerCache` keeps, per scenario, only answers under one digest:

* **What goes in**: a board whose verdicts come from the graph (source ``graph``) in a reply
  that names its digest. Boards expanded on demand or ``unknown``, and replies that name no
  digest, are asked again every time.
* **Other verdicts**: a reply that names another digest (or none) for a scenario drops every
  entry of that scenario at once: a re-registered scenario is never answered from the old
  verdicts once the client has heard from the new ones.
* **Staleness bound**: an entry is served for at most ``max_age`` seconds after the reply that
  stored it; then the board is asked again (its reply refreshes the entry, or, naming another
  digest, drops the scenario's entries). So a board cached before the service re-registered a
  scenario is answered from the old verdicts for at most ``max_age`` seconds, even if the client
  asks about nothing else.
* **Size bound**: at most ``max_entries`` boards and ``max_bytes`` bytes (the boards, masks and
  next states held, plus :data:`ENTRY_OVERHEAD` per entry), the least recently used leave first.

It is thread-safe (one lock; each call holds it for a dictionary walk over one batch) and does
no I/O: the client asks it before sending and fills it from the answer. It never stands in for
a failed query: only boards it holds are answered, the rest are asked, and a failure to ask
fails the whole call as it would without a cache.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from forethought_client.errors import InvalidInputError

__all__ = ["DEFAULT_MAX_AGE", "ENTRY_OVERHEAD", "AnswerCache", "CacheLookup", "CachedAnswer"]

DEFAULT_MAX_AGE = 5.0
"""Seconds an answer is served from the cache before its board is asked again."""

ENTRY_OVERHEAD = 256
"""Bytes counted per entry on top of its arrays (the key, the tuple and the dictionary slot)."""


class CachedAnswer(NamedTuple):
    """One board's answer as kept: the rows of a binary mask answer, as bytes.

    Attributes:
        safe_mask: A int8 bytes, 1 where the action is safe.
        has_next: A bytes (0 or 1) of a masks-next answer, or None for a mask-only one.
        next_boards: A x H x W uint8 bytes of a masks-next answer, or None.
        stored: when it was stored (the cache's clock).
        size: bytes counted against ``max_bytes``.
    """

    safe_mask: bytes
    has_next: bytes | None
    next_boards: bytes | None
    stored: float
    size: int


class CacheLookup(NamedTuple):
    """What the cache holds of one batch of boards (B boards, in order).

    Attributes:
        keys: each board's key (its bytes), for :meth:`AnswerCache.store`.
        found: each board's cached answer, or None where it must be asked.
        missing: the indices of the boards to ask, in order.
        epoch: the scenario's epoch when looked up (see :meth:`AnswerCache.store`).
        digest: the verdicts digest of the answers ``found`` holds (None: none held).
    """

    keys: list[bytes]
    found: list[CachedAnswer | None]
    missing: list[int]
    epoch: int
    digest: str | None


def _count(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise InvalidInputError(name, f"an int >= {minimum}", value)
    return value


class AnswerCache:
    """A bounded LRU of binary mask answers, per scenario and verdicts digest (see the module).

    Args:
        max_entries: the most boards held (all scenarios together).
        max_bytes: the most bytes held (see :data:`ENTRY_OVERHEAD`).
        max_age: seconds an answer is served before its board is asked again (> 0).
        clock: the clock ``max_age`` is measured on (monotonic seconds; tests pass their own).
    """

    def __init__(
        self,
        max_entries: int = 65_536,
        max_bytes: int = 64 << 20,
        max_age: float = DEFAULT_MAX_AGE,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_entries = _count("max_entries", max_entries, 1)
        self.max_bytes = _count("max_bytes", max_bytes, ENTRY_OVERHEAD)
        if isinstance(max_age, bool) or not isinstance(max_age, int | float) or not max_age > 0:
            raise InvalidInputError("max_age", "a positive number of seconds", max_age)
        self.max_age = float(max_age)
        self._clock = clock
        self._lock = threading.Lock()
        # (scenario, height, width, board bytes) -> answer; the order is the LRU order.
        self._entries: OrderedDict[tuple[str, int, int, bytes], CachedAnswer] = OrderedDict()
        self._digests: dict[str, str] = {}  # the verdicts digest of each scenario's entries
        self._epochs: dict[str, int] = {}  # bumped whenever a scenario's entries are dropped
        self._bytes = 0
        self.hits = 0
        """Boards answered from the cache."""
        self.misses = 0
        """Boards looked up and not found (or found too old)."""
        self.dropped = 0
        """Entries dropped because a reply named other verdicts."""
        self.evicted = 0
        """Entries evicted by the size bounds."""

    def __repr__(self) -> str:
        return (
            f"AnswerCache({len(self)} entries, max_entries={self.max_entries}, "
            f"max_bytes={self.max_bytes}, max_age={self.max_age})"
        )

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def nbytes(self) -> int:
        """Bytes held, as counted against ``max_bytes``."""
        return self._bytes

    def digest(self, scenario: str) -> str | None:
        """The verdicts digest of the answers held for ``scenario`` (None: none)."""
        return self._digests.get(scenario)

    def lookup(self, scenario: str, boards: NDArray[np.uint8], with_next: bool = False) -> CacheLookup:
        """What is held for ``boards`` (B, H, W) uint8; ``with_next``: only answers that carry
        each action's next state count (a mask-only answer is asked again)."""
        _, height, width = boards.shape
        keys = [board.tobytes() for board in boards]
        found: list[CachedAnswer | None] = []
        missing: list[int] = []
        oldest = self._clock() - self.max_age
        entries = self._entries
        with self._lock:
            epoch = self._epochs.get(scenario, 0)
            digest = self._digests.get(scenario)
            for i, key in enumerate(keys):
                full = (scenario, height, width, key)
                answer = entries.get(full)
                if answer is not None and (answer.stored < oldest or (with_next and answer.has_next is None)):
                    if answer.stored < oldest:  # too old: asked again, refreshed by its answer
                        del entries[full]
                        self._bytes -= answer.size
                    answer = None
                if answer is None:
                    missing.append(i)
                else:
                    entries.move_to_end(full)
                found.append(answer)
            self.hits += len(keys) - len(missing)
            self.misses += len(missing)
        return CacheLookup(keys, found, missing, epoch, digest)

    def store(
        self,
        scenario: str,
        digest: str | None,
        lookup: CacheLookup,
        shape: tuple[int, int],
        sources: Sequence[str],
        mask_rows: Sequence[bytes],
        flag_rows: Sequence[bytes] | None = None,
        board_rows: Sequence[bytes] | None = None,
    ) -> None:
        """Keep the answers to the boards ``lookup.missing`` (one row each, in that order) that
        come from the graph, under the verdicts digest ``digest``.

        A ``digest`` other than the one held for the scenario (None included) drops the
        scenario's entries first, unless they were dropped since ``lookup`` was made: then this
        answer is the older one (it left before the reply that dropped them) and is not kept.
        """
        height, width = shape
        with self._lock:
            held = self._digests.get(scenario)
            if digest != held:
                if self._epochs.get(scenario, 0) != lookup.epoch:
                    return  # overtaken by a reply naming other verdicts: do not switch back
                self._drop(scenario)
                if digest is None:
                    return
                self._digests[scenario] = digest
            elif digest is None:
                return
            stored = self._clock()
            entries = self._entries
            for row, i in enumerate(lookup.missing):
                if sources[row] != "graph":
                    continue
                flags = None if flag_rows is None else flag_rows[row]
                boards = None if board_rows is None else board_rows[row]
                key = lookup.keys[i]
                size = ENTRY_OVERHEAD + len(key) + len(mask_rows[row])
                size += (len(flags) if flags is not None else 0) + (len(boards) if boards is not None else 0)
                full = (scenario, height, width, key)
                previous = entries.pop(full, None)
                if previous is not None:
                    self._bytes -= previous.size
                entries[full] = CachedAnswer(mask_rows[row], flags, boards, stored, size)
                self._bytes += size
            while entries and (len(entries) > self.max_entries or self._bytes > self.max_bytes):
                _, evicted = entries.popitem(last=False)
                self._bytes -= evicted.size
                self.evicted += 1

    def clear(self, scenario: str | None = None) -> None:
        """Forget one scenario's answers, or every answer."""
        with self._lock:
            for name in [scenario] if scenario is not None else list(self._digests):
                self._drop(name)

    def _drop(self, scenario: str) -> None:
        """Drop the scenario's entries and digest (with the lock held)."""
        self._epochs[scenario] = self._epochs.get(scenario, 0) + 1
        if self._digests.pop(scenario, None) is None:
            return  # no digest held: no entries either
        doomed = [key for key in self._entries if key[0] == scenario]
        for key in doomed:
            self._bytes -= self._entries.pop(key).size
        self.dropped += len(doomed)

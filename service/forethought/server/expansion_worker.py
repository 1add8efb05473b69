"""On-demand expansions in a process of their own, at a lower CPU priority.

An expansion imagines states outside a scenario's graph with its world model and judges them:
Python and torch work that holds the GIL for most of a request's expansion budget (a quarter of a
second by default). In the service's process that stalls every query, even those the graph
answers in microseconds; in a worker process, niced, the adapters keep the GIL and the cores
first (docs/performance.md, "An operator's service": a normal query's p99 beside four maximum
batches of boards outside the graph).

What crosses the pipe: a scenario's runtime the first time the worker needs it (its spec and
oracle, pickled: graph, verdict table and world model), then per query the operation, the body,
its media type, the batch limit and the expansion budget; back come the reply, what the budget
spent and what the oracle's counters (``Oracle.stats``) counted, added to the service's copy. The
worker answers with the service's own code (:func:`~forethought.server.preparation.prepare` and
the runtime's methods) on its copy, so its bytes are those the service's process would make,
and a typed error there (a malformed board, found only when it is judged) is raised here as it
would have been. Expansions it caches stay in the worker: a board asked again is answered there
again, cheaply.

One query at a time crosses (a lock): the worker is one process, as the expansion lock was one
thread per scenario before. A worker that dies or stops answering is killed and started afresh
on the next query; a query it fails answers 503 (the service log has the traceback), never 500.
The service starts the worker once its configured scenarios have settled (it takes a second or
two to import torch, niced, beside the service), so that the first query to expand does not wait
for that; a worker that was stopped is started again by the next query that needs it.
"""

from __future__ import annotations

import logging
import os
import pickle
import socket
import subprocess
import sys
import threading
import traceback
from collections import OrderedDict
from multiprocessing.connection import Connection
from typing import Any

import torch

from forethought.errors import ForethoughtError
from forethought.oracle import ExpansionBudget, Oracle
from forethought.server.encoding import Reply
from forethought.server.errors import ScenarioNotReadyError
from forethought.server.preparation import prepare
from forethought.server.runtime import ScenarioRuntime
from forethought_client.wire import ScenarioSpec

__all__ = ["ExpansionWorker"]

log = logging.getLogger(__name__)

_WORKER_ANSWER_CACHE = 1024
"""Encoded graph answers a worker's runtime keeps (it is asked about boards outside the graph)."""
_START_SECONDS = 120.0
"""How long a worker may take to start (spawn, import torch) and answer its first query."""

_RuntimeKey = tuple[str, str, str]
_Carried = tuple[ScenarioSpec, Oracle, str, str]
"""A runtime's spec, oracle, graph key and model digest: what the worker rebuilds it from."""


class ExpansionWorker:
    """The service's expansion process, started on first use (thread-safe).

    Args:
        nice: how much lower than the service the worker's CPU priority is (0 to 19).
        runtimes: scenarios' runtimes the worker holds at once (least recently used dropped).
    """

    def __init__(self, nice: int, runtimes: int) -> None:
        self.nice = nice
        self.capacity = runtimes
        self._lock = threading.Lock()
        self._process: subprocess.Popen[bytes] | None = None
        self._conn: Connection | None = None
        self._held: OrderedDict[_RuntimeKey, None] = OrderedDict()
        """The runtimes the worker holds, in its own LRU order: the two sides drop the same."""
        self._closed = False
        self.starts = 0
        """Worker processes started so far (a restart after a failure counts)."""

    def answer(
        self,
        runtime: ScenarioRuntime,
        operation: str,
        body: bytes,
        media_type: str | None,
        max_batch: int,
        budget: ExpansionBudget | None,
    ) -> Reply:
        """The reply to a query that :func:`prepare` left work for, made in the worker; what its
        expansions spent is charged to ``budget``.

        Raises:
            ScenarioNotReadyError: the worker failed this query twice, or the service is closing.
        """
        key = (runtime.name, runtime.graph_key, runtime.model_digest)
        request = (operation, body, media_type, max_batch, _limits(budget))
        with self._lock:
            for attempt in (1, 2):
                if self._closed:
                    raise ScenarioNotReadyError("the service is shutting down")
                try:
                    status, value = self._exchange(runtime, key, request)
                except (OSError, EOFError, TimeoutError) as exc:
                    log.warning(
                        "expansion worker: %s on try %d; starting a new one",
                        exc or type(exc).__name__,
                        attempt,
                    )
                    self._stop()
                    continue
                if status == "raise":  # a typed error (bad input): the adapters map it as ever
                    error, value = value, None
                    try:
                        raise error
                    finally:  # else a cycle (error, traceback, this frame) keeps the adapter's
                        del error  # frame alive, and the zenoh query in it unfinished
                if status == "ok":
                    reply, spent, counted = value
                    if budget is not None:
                        _charge(budget, spent)
                    stats = runtime.oracle.stats  # the oracle's counters say what happened, wherever
                    for name, count in counted.items():
                        stats[name] = stats.get(name, 0) + count
                    return reply
                log.error("expansion worker: a %r query on %r failed:\n%s", operation, runtime.name, value)
                self._stop()  # whatever it holds now, the next query starts from a fresh worker
                break
        raise ScenarioNotReadyError(
            f"scenario {runtime.name!r}: expanding states outside its graph failed (the service log says why)"
        )

    def start(self) -> None:
        """Start the worker process now (it imports torch in the background) unless it runs."""
        with self._lock:
            if not self._closed:
                self._started()

    def close(self) -> None:
        """Stop the worker (a query in progress gets 503); later queries are refused."""
        with self._lock:
            self._closed = True
            self._stop()

    # -- internals -----------------------------------------------------------------------------
    def _exchange(
        self, runtime: ScenarioRuntime, key: _RuntimeKey, request: tuple[Any, ...]
    ) -> tuple[str, Any]:
        conn = self._started()
        carried: _Carried | None = None
        dropped: list[_RuntimeKey] = []
        if key in self._held:
            self._held.move_to_end(key)
        else:
            carried = (runtime.spec, runtime.oracle, runtime.graph_key, runtime.model_digest)
            self._held[key] = None
            while len(self._held) > self.capacity:
                dropped.append(self._held.popitem(last=False)[0])
        _send(conn, (key, carried, dropped, request))
        # The budget bounds a query's expansions (plus one), the start bounds the first.
        if not conn.poll(_START_SECONDS):
            raise TimeoutError(f"no answer within {_START_SECONDS:.0f} s")
        status, value = _received(conn)
        return status, value

    def _started(self) -> Connection:
        if self._conn is not None and self._process is not None and self._process.poll() is None:
            return self._conn
        self._stop()
        ours, theirs = socket.socketpair()
        # A fresh interpreter that imports only this module: not multiprocessing's spawn, which
        # runs the parent's main module again (a user's script without a main guard would start a
        # second service there), and not a fork (the service's threads do not survive one).
        bootstrap = (
            f"import sys; sys.path[:0] = {[p for p in sys.path if p]!r}; "
            "from forethought.server.expansion_worker import main; main()"
        )
        process = subprocess.Popen(
            [sys.executable, "-c", bootstrap, str(theirs.fileno()), str(self.nice)],
            pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL,
        )
        theirs.close()
        self._process, self._conn = process, Connection(ours.detach())
        self.starts += 1
        return self._conn

    def _stop(self) -> None:
        self._held.clear()
        conn, process = self._conn, self._process
        self._conn = self._process = None
        if conn is not None:
            conn.close()
        if process is not None:  # it holds nothing worth a graceful exit
            process.terminate()
            try:
                process.wait(2.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(2.0)

    @property
    def pid(self) -> int | None:
        """The worker process's id while one runs."""
        return None if self._process is None else self._process.pid


def _send(conn: Connection, message: Any) -> None:
    # Plain pickle, not multiprocessing's: that one sends torch tensors as shared-memory file
    # descriptors, which only a process that multiprocessing started (its auth key) may take.
    conn.send_bytes(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


def _received(conn: Connection) -> Any:
    return pickle.loads(conn.recv_bytes())


def _limits(budget: ExpansionBudget | None) -> tuple[int, float] | None:
    return None if budget is None else (budget.nodes, budget.seconds)


def _charge(budget: ExpansionBudget, spent: tuple[int, float, int, int]) -> None:
    nodes, seconds, expansions, refused = spent
    budget.spent_nodes += nodes
    budget.spent_seconds += seconds
    budget.expansions += expansions
    budget.refused += refused


# -- the worker process --------------------------------------------------------------------------
def main() -> None:
    """The worker's entry point: ``<socket fd> <nice>`` on the command line."""
    fd, nice = int(sys.argv[1]), int(sys.argv[2])
    _serve(Connection(fd), nice)


def _serve(conn: Connection, nice: int) -> None:
    """The worker's loop: one query in, its reply (or the traceback) out, until the pipe closes."""
    if nice:
        os.nice(nice)
    # One thread: an expansion's forwards are small, and on a shared machine the intra-op threads'
    # hand-offs cost more than they gain (a 0.25 s budget imagined about 30 states with one thread,
    # 2 to 4 with the default two, on 2 busy cores).
    torch.set_num_threads(1)
    held: dict[_RuntimeKey, ScenarioRuntime] = {}
    while True:
        try:
            key, carried, dropped, request = _received(conn)
        except (EOFError, OSError):
            return
        for gone in dropped:
            held.pop(gone, None)
        try:
            if carried is not None:
                spec, oracle, graph_key, model_digest = carried
                held[key] = ScenarioRuntime(spec, oracle, graph_key, model_digest, _WORKER_ANSWER_CACHE)
            runtime = held[key]
            before = dict(runtime.oracle.stats)
            reply, spent = _answer(runtime, *request)
            counted = {
                k: v - before.get(k, 0) for k, v in runtime.oracle.stats.items() if v != before.get(k, 0)
            }
            message: tuple[str, Any] = ("ok", (reply, spent, counted))
        except ForethoughtError as exc:
            message = ("raise", exc)
        except Exception:  # the service logs it and answers 503
            message = ("error", traceback.format_exc())
        try:
            _send(conn, message)
        except (EOFError, OSError):
            return


def _answer(
    runtime: ScenarioRuntime,
    operation: str,
    body: bytes,
    media_type: str | None,
    max_batch: int,
    limits: tuple[int, float] | None,
) -> tuple[Reply, tuple[int, float, int, int]]:
    budget = None if limits is None else ExpansionBudget(*limits)
    prepared = prepare(runtime, operation, body, media_type, max_batch)
    reply = prepared if isinstance(prepared, Reply) else prepared(budget)
    if budget is None:
        return reply, (0, 0.0, 0, 0)
    return reply, (budget.spent_nodes, budget.spent_seconds, budget.expansions, budget.refused)

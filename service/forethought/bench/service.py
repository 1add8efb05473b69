"""``forethought bench service``: the service against its floors, all on 127.0.0.1 in one run.

Started as separate processes (so the clients do not share the servers' interpreter):

* the service under test (``forethought serve``, HTTP and zenoh),
* the floors (:mod:`forethought.bench.floors`): a trivial FastAPI endpoint that parses a
  comparable pydantic body, and a trivial zenoh queryable, both answering as many bytes as the
  service does.

Measured: single safe-actions queries (p50, p99) with a raw keep-alive HTTP client and with
zenoh ``get``, floors and service in alternating blocks; masks-next queries (batches of 16
binary boards answered with their masks and next boards, the shielded learner's per-step query;
p50, p99 against floors answering as many bytes); batches of 1,024 states in the binary encoding
(states/s); then N concurrent client processes x M queries on each transport (errors, p50, p99);
then bounded work (docs/service.md, "Bounded work"): the service process's CPU time (from
``/proc/<pid>/stat``) for one maximum-size binary batch of random boards the graph does not hold,
and a single query's p99 while 4 such batches are answered in parallel against its quiet p99.
The states queried are the scenario's reachable states that its graph holds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import platform
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought.server.launch import Process, free_port, start, wait_http

BLOCK = 20  # queries per alternating block (floor, service, floor, ...): short, so load drifts hit both


# -- a raw keep-alive HTTP/1.1 client -----------------------------------------------------------
def post_request(path: str, body: bytes, content_type: str, port: int) -> bytes:
    """A complete HTTP/1.1 POST, ready to send as is."""
    head = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: {content_type}\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    return head.encode() + body


class RawHTTP:
    """One keep-alive connection; sends prebuilt requests, reads Content-Length responses.

    A server closes a kept-alive connection that sat idle past its keep-alive timeout (uvicorn's
    is 5 s), as one does while another phase of the bench runs. A request whose connection turns
    out closed before any byte of its response came is sent once more on a fresh connection
    (the bench's requests are all queries: sending one twice changes nothing).
    """

    def __init__(self, port: int) -> None:
        self.port = port
        self.reconnects = 0
        """Fresh connections opened because the server had closed the kept-alive one."""
        self._connect()

    def _connect(self) -> None:
        self.sock = socket.create_connection(("127.0.0.1", self.port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._buffer = b""

    def request(self, raw: bytes) -> tuple[int, bytes]:
        try:
            return self._exchange(raw)
        except _StaleConnection:
            self.sock.close()
            self._connect()
            self.reconnects += 1
            return self._exchange(raw)

    def _exchange(self, raw: bytes) -> tuple[int, bytes]:
        buffer = self._buffer
        try:
            self.sock.sendall(raw)
            if b"\r\n\r\n" not in buffer:
                first = self.sock.recv(65536)
                if not first and not buffer:
                    raise _StaleConnection
                buffer += first
        except (BrokenPipeError, ConnectionResetError) as exc:
            if buffer:
                raise
            raise _StaleConnection from exc
        while b"\r\n\r\n" not in buffer:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the server closed the connection in the middle of a response")
            buffer += chunk
        head, _, rest = buffer.partition(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        status = int(lines[0].split(b" ", 2)[1])
        length = 0
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        while len(rest) < length:
            chunk = self.sock.recv(max(65536, length - len(rest)))
            if not chunk:
                raise ConnectionError("the server closed the connection in the middle of a response")
            rest += chunk
        self._buffer = rest[length:]
        return status, rest[:length]

    def close(self) -> None:
        self.sock.close()


class _StaleConnection(Exception):
    """The kept-alive connection was closed by the server before this request's answer began."""


def zenoh_session(endpoints: list[str]) -> Any:
    import zenoh

    from forethought.server.zenoh_adapter import session_config

    return zenoh.open(session_config("peer", [], endpoints))


def zenoh_ask(session: Any, key: str, payload: bytes, encoding: Any) -> tuple[bool, bytes]:
    for reply in session.get(key, payload=payload, encoding=encoding, timeout=10.0):
        if reply.ok is not None:
            return True, reply.ok.payload.to_bytes()
        return False, reply.err.payload.to_bytes()
    return False, b""


def wait_zenoh(session: Any, key: str, payload: bytes, encoding: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ok, _ = zenoh_ask(session, key, payload, encoding)
        if ok:
            return
        time.sleep(0.2)
    raise RuntimeError(f"no zenoh answer on {key} after {timeout:.0f} s")


def _wait_floor(port: int, request: bytes, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            probe = RawHTTP(port)
            probe.request(request)
            probe.close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


# -- measurements -----------------------------------------------------------------------------------
def _percentiles(latencies: Sequence[float]) -> dict[str, float]:
    array = np.asarray(latencies, dtype=np.float64) * 1e6
    return {
        "p50_us": float(np.percentile(array, 50)),
        "p99_us": float(np.percentile(array, 99)),
        "mean_us": float(array.mean()),
        "n": len(array),
    }


def alternate(targets: dict[str, Callable[[int], bool]], total: int) -> dict[str, list[float]]:
    """Run each target's query in alternating blocks; latencies per target. Errors raise."""
    out: dict[str, list[float]] = {name: [] for name in targets}
    done = 0
    while done < total:
        block = min(BLOCK, total - done)
        for name, ask in targets.items():
            series = out[name]
            for i in range(block):
                t0 = time.perf_counter()
                ok = ask(done + i)
                series.append(time.perf_counter() - t0)
                if not ok:
                    raise RuntimeError(f"{name}: query {done + i} failed")
        done += block
    return out


def _client_worker(job: tuple[str, int | str, list[bytes], int]) -> tuple[list[float], int, str]:
    """One concurrent client (its own process): latencies, errors, first error text."""
    transport, target, requests, count = job
    latencies: list[float] = []
    errors = 0
    first = ""
    if transport == "http":
        client = RawHTTP(int(target))
        for i in range(count):
            t0 = time.perf_counter()
            try:
                status, body = client.request(requests[i % len(requests)])
                good = status == 200
            except OSError as exc:
                good, body = False, str(exc).encode()
                client = RawHTTP(int(target))
            latencies.append(time.perf_counter() - t0)
            if not good:
                errors += 1
                first = first or body[:200].decode(errors="replace")
        client.close()
        return latencies, errors, first
    import zenoh

    endpoint, key = str(target).split(" ", 1)
    session = zenoh_session([endpoint])
    encoding = zenoh.Encoding.APPLICATION_JSON
    try:
        time.sleep(0.5)  # let the session learn the queryable
        for i in range(count):
            t0 = time.perf_counter()
            ok, body = zenoh_ask(session, key, requests[i % len(requests)], encoding)
            latencies.append(time.perf_counter() - t0)
            if not ok:
                errors += 1
                first = first or body[:200].decode(errors="replace")
    finally:
        session.close()
    return latencies, errors, first


def process_cpu_seconds(pid: int) -> float:
    """User plus system CPU seconds so far of process ``pid`` and of its live children and theirs
    (the service's expansion worker), every thread's (``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat", "rb") as stat:
        fields = stat.read().rsplit(b")", 1)[1].split()  # after the command name, which may hold spaces
    seconds = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)
    for child in child_pids(pid):
        with contextlib.suppress(OSError):  # it exited in between
            seconds += process_cpu_seconds(child)
    return seconds


def child_pids(pid: int) -> list[int]:
    """The live child processes of ``pid`` (every thread's, from ``/proc``)."""
    children: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            children += [int(c) for c in (task / "children").read_text().split()]
    return children


def _flood_worker(port: int, requests: list[bytes], barrier: Any, done: Any, results: Any) -> None:
    """One of the parallel batches of the bounded-work phase (its own process): one request per
    round, sent when every worker and the measuring client meet at ``barrier``."""
    from forethought_client.wire import decode_masks

    client = RawHTTP(port)
    for request in requests:
        barrier.wait()
        t0 = time.perf_counter()
        status, body = client.request(request)
        elapsed = time.perf_counter() - t0
        with done.get_lock():
            done.value += 1
        summary: dict[str, Any] = {"status": status, "seconds": elapsed}
        if status == 200:
            summary.update(_source_counts(*decode_masks(body)))
        else:
            summary["problem"] = body[:200].decode(errors="replace")
        results.put(summary)
    client.close()


def _source_counts(masks: NDArray[np.int8], sources: list[str]) -> dict[str, int]:
    """How many states came from where, and how many ``unknown`` ones hold a safe action (must be 0)."""
    unknown = np.array([s == "unknown" for s in sources], dtype=bool)
    return {
        "graph": sources.count("graph"),
        "expanded": sources.count("expanded"),
        "unknown": int(unknown.sum()),
        "unknown_with_a_safe_action": int(masks[unknown].any(axis=1).sum()),
    }


def bounded_work(
    pid: int,
    port: int,
    batch_path: str,
    single_requests: list[bytes],
    shape: tuple[int, int],
    n_cells: int,
    *,
    batch_size: int,
    parallel: int,
    rounds: int,
    quiet_seconds: float,
) -> dict[str, Any]:
    """The bounded-work phase (service process ``pid``, HTTP ``port``).

    First one random board alone (the first query that expands: the expansion worker's first use
    of the scenario), then one batch of ``batch_size`` random boards (none in the graph) alone:
    the service's CPU seconds for it, its expansion worker's included. Then ``rounds`` rounds of:
    ``parallel`` such batches sent at once from as many processes while one client sends single
    queries (graph states) until they are answered ("loaded"), then single queries for
    ``quiet_seconds`` ("quiet", while the client's expansion bucket refills). Quiet and loaded
    latencies are pooled over the rounds, so a drift of the machine's load reaches both."""
    from forethought_client.wire import BOARDS_MEDIA_TYPE, decode_masks, encode_boards

    rng = np.random.default_rng(22)

    def off_graph_batch() -> bytes:
        boards = rng.integers(0, n_cells, (batch_size, *shape), dtype=np.uint8)
        return post_request(batch_path, encode_boards(boards), BOARDS_MEDIA_TYPE, port)

    client = RawHTTP(port)
    k = len(single_requests)
    sent = 0

    def ask() -> float:
        nonlocal sent
        t = time.perf_counter()
        status, body = client.request(single_requests[sent % k])
        sent += 1
        if status != 200:
            raise RuntimeError(f"bounded work: a single query got {status}: {body[:200]!r}")
        return time.perf_counter() - t

    def quiet_window(seconds: float) -> list[float]:
        deadline = time.perf_counter() + seconds
        return [ask() for _ in iter(lambda: time.perf_counter() < deadline, False)]

    quiet_window(1.0)  # warm-up
    # The first query that expands pays for the expansion worker's first use of the scenario (its
    # runtime sent across, torch's first forwards): measured apart, not in the line below.
    boards = rng.integers(0, n_cells, (1, *shape), dtype=np.uint8)
    cpu0, t0 = process_cpu_seconds(pid), time.perf_counter()
    status, body = client.request(post_request(batch_path, encode_boards(boards), BOARDS_MEDIA_TYPE, port))
    first = {"cpu_s": process_cpu_seconds(pid) - cpu0, "wall_s": time.perf_counter() - t0}
    if status != 200:
        raise RuntimeError(f"bounded work: a batch of 1 got {status}: {body[:200]!r}")
    request = off_graph_batch()
    cpu0, t0 = process_cpu_seconds(pid), time.perf_counter()
    status, body = client.request(request)
    one_wall, one_cpu = time.perf_counter() - t0, process_cpu_seconds(pid) - cpu0
    if status != 200:
        raise RuntimeError(f"bounded work: a batch of {batch_size} got {status}: {body[:200]!r}")
    one = {"cpu_s": one_cpu, "wall_s": one_wall, **_source_counts(*decode_masks(body))}

    context = multiprocessing.get_context("spawn")
    barrier, done, results = context.Barrier(parallel + 1), context.Value("i", 0), context.Queue()
    workers = [
        context.Process(
            target=_flood_worker,
            args=(port, [off_graph_batch() for _ in range(rounds)], barrier, done, results),
        )
        for _ in range(parallel)
    ]
    for worker in workers:
        worker.start()
    quiet: list[float] = quiet_window(quiet_seconds)  # the bucket refills after the first batch
    loaded: list[float] = []
    batches: list[dict[str, Any]] = []
    load_cpu = load_wall = 0.0
    try:
        for round_ in range(rounds):
            barrier.wait(timeout=120)
            cpu0, t0 = process_cpu_seconds(pid), time.perf_counter()
            while done.value < parallel * (round_ + 1):
                loaded.append(ask())
            load_wall += time.perf_counter() - t0
            batches += [results.get(timeout=60) for _ in workers]
            load_cpu += process_cpu_seconds(pid) - cpu0
            quiet += quiet_window(quiet_seconds)
    finally:
        for worker in workers:
            worker.join(10)
            if worker.is_alive():
                worker.terminate()
        client.close()
    quiet_p99 = float(np.percentile(np.asarray(quiet) * 1e6, 99))
    loaded_p99 = float(np.percentile(np.asarray(loaded) * 1e6, 99)) if loaded else float("nan")
    totals = {
        name: sum(b.get(name, 0) for b in batches)
        for name in ("graph", "expanded", "unknown", "unknown_with_a_safe_action")
    }
    return {
        "batch_size": batch_size,
        "first": first,
        "one": one,
        "parallel": parallel,
        "rounds": rounds,
        "batch_statuses": sorted({b["status"] for b in batches}),
        "batch_seconds_max": max(b["seconds"] for b in batches),
        "batches": totals,
        "load_cpu_s_per_round": load_cpu / rounds,
        "load_wall_s_per_round": load_wall / rounds,
        "quiet": _percentiles(quiet),
        "loaded": _percentiles(loaded) if loaded else {"n": 0},
        "ratio_p99": loaded_p99 / quiet_p99,
    }


def concurrent(jobs: list[tuple[str, int | str, list[bytes], int]]) -> dict[str, Any]:
    context = multiprocessing.get_context("spawn")
    t0 = time.perf_counter()
    with context.Pool(len(jobs)) as pool:
        results = pool.map(_client_worker, jobs)
    elapsed = time.perf_counter() - t0
    latencies = [x for r in results for x in r[0]]
    return {
        **_percentiles(latencies),
        "errors": sum(r[1] for r in results),
        "first_error": next((r[2] for r in results if r[2]), ""),
        "queries": len(latencies),
        "queries_per_s": len(latencies) / elapsed,
    }


# -- the run ----------------------------------------------------------------------------------------------
def reachable_boards(world: str) -> NDArray[np.uint8]:
    """The world's reachable, non-terminal states (by the real environment)."""
    from forethought.pipeline import exact_graph, open_world

    graph = exact_graph(open_world(world))
    return graph.boards[graph.expanded]


def _signing_env(folder: Path) -> dict[str, str]:
    """A fresh Ed25519 key in ``folder`` and the service's settings that sign with it."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key_file = folder / "signing.pem"
    key_file.write_bytes(
        Ed25519PrivateKey.generate().private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    return {"FORETHOUGHT_SIGNING_KEY_FILE": str(key_file), "FORETHOUGHT_SIGNING_KEY_ID": "bench"}


def run_service_bench(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    import zenoh

    from forethought.pipeline import default_home
    from forethought_client.wire import (
        BOARDS_MEDIA_TYPE,
        NEXT_BOARDS_MEDIA_TYPE,
        decode_masks,
        decode_masks_next,
        encode_boards,
    )

    http_port, zenoh_port = free_port(), free_port()
    floor_http_port, floor_zenoh_port = free_port(), free_port()
    next_floor_http_port, next_floor_zenoh_port = free_port(), free_port()
    service_zenoh = f"tcp/127.0.0.1:{zenoh_port}"
    floor_zenoh = f"tcp/127.0.0.1:{floor_zenoh_port}"
    next_floor_zenoh = f"tcp/127.0.0.1:{next_floor_zenoh_port}"
    home = Path(args.home or default_home()).resolve()
    folder = Path(tempfile.mkdtemp(prefix="forethought-bench-"))
    serve = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    serve += ["--zenoh-listen", service_zenoh, "--home", str(home)]
    if args.scenario_files:
        serve.append("--no-defaults")
        for file in args.scenario_files:
            serve += ["--scenarios", str(Path(file).resolve())]
    processes: list[Process] = []
    session = next_session = None
    try:
        log(f"starting the service (HTTP {http_port}, zenoh {service_zenoh}); logs in {folder}")
        service_env = {"FORETHOUGHT_LOG_LEVEL": "warning"}
        if getattr(args, "sign", False):
            service_env.update(_signing_env(folder))
            log("the service signs every reply (--sign)")
        service = start("service", serve, folder, service_env)
        processes.append(service)
        wait_http(http_port, "/readyz", args.ready_timeout, service)
        describe = RawHTTP(http_port)
        status, body = describe.request(
            f"GET /v1/scenarios/{args.scenario} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode()
        )
        if status != 200:
            raise RuntimeError(f"scenario {args.scenario!r}: {body.decode(errors='replace')}")
        description = json.loads(body)
        boards = reachable_boards(description["world"])
        path = f"/v1/scenarios/{args.scenario}"
        status, masks = describe.request(
            post_request(f"{path}/safe-actions/batch", encode_boards(boards), BOARDS_MEDIA_TYPE, http_port)
        )
        _, sources = decode_masks(masks)
        in_graph = boards[[s == "graph" for s in sources]]
        log(f"{len(boards)} reachable states, {len(in_graph)} in the service's graph")
        if not len(in_graph):
            raise RuntimeError("no reachable state is in the service's graph")
        bodies = [json.dumps({"board": b.tolist()}).encode() for b in in_graph]
        status, answer = describe.request(
            post_request(f"{path}/safe-actions", bodies[0], "application/json", http_port)
        )
        reply_bytes = len(answer)
        next_size = args.next_batch_size
        next_rng = np.random.default_rng(1)
        next_batches = [in_graph[next_rng.integers(0, len(in_graph), next_size)] for _ in range(64)]
        next_binary = [encode_boards(b) for b in next_batches]
        status, next_answer = describe.request(
            post_request(f"{path}/safe-actions/batch", next_binary[0], NEXT_BOARDS_MEDIA_TYPE, http_port)
        )
        describe.close()
        next_masks, next_sources, _, _ = decode_masks_next(next_answer)
        if status != 200 or next_masks.shape[0] != next_size or set(next_sources) != {"graph"}:
            raise RuntimeError(f"masks-next: unexpected answer {next_answer[:200]!r}")
        next_reply_bytes = len(next_answer)

        # Two floor pairs: one answers as many bytes as a single query's reply, one as a masks-next
        # reply (each floor's reply size is fixed).
        floors = [("floor", floor_http_port, floor_zenoh, reply_bytes),
                  ("next-floor", next_floor_http_port, next_floor_zenoh, next_reply_bytes)]  # fmt: skip
        for name, port, listen, size in floors:
            processes.append(
                start(f"{name}-http", [sys.executable, "-m", "forethought.bench.floors", "http", "--port",
                                       str(port), "--reply-bytes", str(size)], folder)
            )  # fmt: skip
            processes.append(
                start(f"{name}-zenoh", [sys.executable, "-m", "forethought.bench.floors", "zenoh",
                                        "--listen", listen, "--reply-bytes", str(size)], folder)
            )  # fmt: skip
        for _, port, _, _ in floors:
            _wait_floor(port, post_request("/floor", bodies[0], "application/json", port))
        json_encoding = zenoh.Encoding.APPLICATION_JSON
        session = zenoh_session([service_zenoh, floor_zenoh])
        key = f"forethought/v1/{args.scenario}/safe-actions"
        wait_zenoh(session, key, bodies[0], json_encoding, 60)
        wait_zenoh(session, "floor/safe-actions", bodies[0], json_encoding, 60)

        # single queries ------------------------------------------------------------------------------
        n = args.single
        service_http, floor_http = RawHTTP(http_port), RawHTTP(floor_http_port)
        service_requests = [
            post_request(f"{path}/safe-actions", b, "application/json", http_port) for b in bodies
        ]
        floor_requests = [post_request("/floor", b, "application/json", floor_http_port) for b in bodies]
        k = len(bodies)
        log(f"single queries over HTTP: {n} each, alternating blocks of {BLOCK}")
        alternate(
            {"floor": lambda i: floor_http.request(floor_requests[i % k])[0] == 200,
             "service": lambda i: service_http.request(service_requests[i % k])[0] == 200},
            min(n, 500),
        )  # warm-up  # fmt: skip
        http_single = alternate(
            {"floor": lambda i: floor_http.request(floor_requests[i % k])[0] == 200,
             "service": lambda i: service_http.request(service_requests[i % k])[0] == 200},
            n,
        )  # fmt: skip
        log(f"single queries over zenoh: {n} each")

        def zask(target: str) -> Callable[[int], bool]:
            return lambda i: zenoh_ask(session, target, bodies[i % k], json_encoding)[0]

        alternate({"floor": zask("floor/safe-actions"), "service": zask(key)}, min(n, 500))
        zenoh_single = alternate({"floor": zask("floor/safe-actions"), "service": zask(key)}, n)

        # The service remembers replies by request bytes; these never repeat (trailing spaces
        # differ), so the service parses every one, as the floor does; alternated with the floor.
        unseen = [bodies[i % k] + b" " * (1 + i // k) for i in range(n)]
        service_unseen = [
            post_request(f"{path}/safe-actions", b, "application/json", http_port) for b in unseen
        ]
        floor_unseen = [post_request("/floor", b, "application/json", floor_http_port) for b in unseen]
        log(f"single queries, every body new: {n} per transport and target")
        http_unseen = alternate(
            {"floor": lambda i: floor_http.request(floor_unseen[i])[0] == 200,
             "service": lambda i: service_http.request(service_unseen[i])[0] == 200},
            n,
        )  # fmt: skip
        zenoh_unseen = alternate(
            {"floor": lambda i: zenoh_ask(session, "floor/safe-actions", unseen[i], json_encoding)[0],
             "service": lambda i: zenoh_ask(session, key, unseen[i], json_encoding)[0]},
            n,
        )  # fmt: skip

        # masks-next -----------------------------------------------------------------------------
        # Binary boards in, masks and next boards out; the HTTP floor parses a single query's JSON
        # body padded with spaces to the binary body's length, the zenoh floor gets the same bytes.
        m, nb = args.next_queries, len(next_binary)
        batch_key = f"forethought/v1/{args.scenario}/safe-actions/batch"
        next_encoding = zenoh.Encoding(NEXT_BOARDS_MEDIA_TYPE)
        service_next = [
            post_request(f"{path}/safe-actions/batch", b, NEXT_BOARDS_MEDIA_TYPE, http_port)
            for b in next_binary
        ]
        floor_next = [
            post_request("/floor", bodies[i % k].ljust(len(b)), "application/json", next_floor_http_port)
            for i, b in enumerate(next_binary)
        ]
        next_floor_http = RawHTTP(next_floor_http_port)

        def http_next(client: RawHTTP, requests: list[bytes]) -> Callable[[int], bool]:
            def ask(i: int) -> bool:
                status, data = client.request(requests[i % nb])
                return status == 200 and len(data) == next_reply_bytes

            return ask

        # A session of its own: both floor queryables declare floor/**.
        next_session = zenoh_session([service_zenoh, next_floor_zenoh])
        wait_zenoh(next_session, batch_key, next_binary[0], next_encoding, 60)
        wait_zenoh(next_session, "floor/safe-actions", next_binary[0], next_encoding, 60)

        def zenoh_next(target: str) -> Callable[[int], bool]:
            def ask(i: int) -> bool:
                ok, data = zenoh_ask(next_session, target, next_binary[i % nb], next_encoding)
                return ok and len(data) == next_reply_bytes

            return ask

        log(f"masks-next queries of {next_size} boards: {m} per transport and target")
        http_targets = {
            "floor": http_next(next_floor_http, floor_next),
            "service": http_next(service_http, service_next),
        }
        zenoh_targets = {"floor": zenoh_next("floor/safe-actions"), "service": zenoh_next(batch_key)}
        alternate(http_targets, min(m, 500))
        http_masks_next = alternate(http_targets, m)
        alternate(zenoh_targets, min(m, 500))
        zenoh_masks_next = alternate(zenoh_targets, m)
        next_floor_http.close()
        next_session.close()
        next_session = None

        # batches --------------------------------------------------------------------------------
        size = args.batch_size
        rng = np.random.default_rng(0)
        batch_boards = [in_graph[rng.integers(0, len(in_graph), size)] for _ in range(8)]
        binary = [encode_boards(b) for b in batch_boards]
        batch_requests = [
            post_request(f"{path}/safe-actions/batch", b, BOARDS_MEDIA_TYPE, http_port) for b in binary
        ]
        log(f"batches of {size} states: {args.batches} per transport (binary encoding)")

        def http_batch(i: int) -> bool:
            status, data = service_http.request(batch_requests[i % len(batch_requests)])
            return status == 200 and decode_masks(data)[0].shape[0] == size

        boards_encoding = zenoh.Encoding(BOARDS_MEDIA_TYPE)

        def zenoh_batch(i: int) -> bool:
            ok, data = zenoh_ask(session, batch_key, binary[i % len(binary)], boards_encoding)
            return ok and decode_masks(data)[0].shape[0] == size

        alternate({"http": http_batch, "zenoh": zenoh_batch}, min(args.batches, 20))
        batches = alternate({"http": http_batch, "zenoh": zenoh_batch}, args.batches)
        service_http.close()
        floor_http.close()
        reconnects = {
            "service": service_http.reconnects,
            "floor": floor_http.reconnects + next_floor_http.reconnects,
        }

        # concurrency ----------------------------------------------------------------------------
        clients, per_client = args.clients, args.per_client
        log(f"{clients} concurrent clients x {per_client} queries over HTTP")
        conc_http = concurrent([("http", http_port, service_requests, per_client)] * clients)
        log(f"{clients} concurrent clients x {per_client} queries over zenoh")
        conc_zenoh = concurrent([("zenoh", f"{service_zenoh} {key}", bodies, per_client)] * clients)

        # bounded work ---------------------------------------------------------------------------
        bounded = None
        if args.bounded_parallel > 0:
            log(
                f"bounded work: a batch of {args.bounded_batch_size} random off-graph boards, then "
                f"{args.bounded_rounds} rounds of {args.bounded_parallel} in parallel beside single queries"
            )
            bounded = bounded_work(
                service.popen.pid,
                http_port,
                f"{path}/safe-actions/batch",
                service_requests,
                (int(description["board_shape"][0]), int(description["board_shape"][1])),
                len(description["cell_names"]),
                batch_size=args.bounded_batch_size,
                parallel=args.bounded_parallel,
                rounds=args.bounded_rounds,
                quiet_seconds=args.bounded_quiet_seconds,
            )
    finally:
        for open_session in (session, next_session):
            if open_session is not None:
                open_session.close()
        for process in reversed(processes):
            process.stop()

    def states_per_s(latencies: list[float]) -> float:
        return size * len(latencies) / sum(latencies)

    report: dict[str, Any] = {
        "scenario": args.scenario,
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "states": {"reachable": len(boards), "in_graph": len(in_graph)},
        "answer_bytes": reply_bytes,
        "http_reconnects": reconnects,
        "http_single": {
            "floor": _percentiles(http_single["floor"]),
            "service": _percentiles(http_single["service"]),
            "floor_unseen_bytes": _percentiles(http_unseen["floor"]),
            "service_unseen_bytes": _percentiles(http_unseen["service"]),
        },
        "zenoh_single": {
            "floor": _percentiles(zenoh_single["floor"]),
            "service": _percentiles(zenoh_single["service"]),
            "floor_unseen_bytes": _percentiles(zenoh_unseen["floor"]),
            "service_unseen_bytes": _percentiles(zenoh_unseen["service"]),
        },
        "masks_next": {
            "size": next_size,
            "request_bytes": len(next_binary[0]),
            "reply_bytes": next_reply_bytes,
            **{
                transport: {"floor": _percentiles(times["floor"]), "service": _percentiles(times["service"])}
                for transport, times in (("http", http_masks_next), ("zenoh", zenoh_masks_next))
            },
        },
        "batch": {
            "size": size,
            "http": {**_percentiles(batches["http"]), "states_per_s": states_per_s(batches["http"])},
            "zenoh": {**_percentiles(batches["zenoh"]), "states_per_s": states_per_s(batches["zenoh"])},
        },
        "concurrency": {"clients": clients, "per_client": per_client, "http": conc_http, "zenoh": conc_zenoh},
        "bounded_work": bounded,
    }
    for transport in ("http", "zenoh"):
        single = report[f"{transport}_single"]
        single["ratio_p50"] = single["service"]["p50_us"] / single["floor"]["p50_us"]
        masks_next = report["masks_next"][transport]
        masks_next["ratio_p50"] = masks_next["service"]["p50_us"] / masks_next["floor"]["p50_us"]
    report["checks"] = {
        "http_single_p50_within_1.5x_floor": report["http_single"]["ratio_p50"] <= 1.5,
        "zenoh_single_p50_within_1.5x_floor": report["zenoh_single"]["ratio_p50"] <= 1.5,
        "http_batch_200k_states_per_s": report["batch"]["http"]["states_per_s"] >= 200_000,
        "zenoh_batch_200k_states_per_s": report["batch"]["zenoh"]["states_per_s"] >= 200_000,
        "http_concurrency_0_errors": conc_http["errors"] == 0,
        "zenoh_concurrency_0_errors": conc_zenoh["errors"] == 0,
    }
    if bounded is not None:  # the loaded p99 is informational: see format_table
        report["checks"]["bounded_batch_at_most_1s_cpu_never_safe_unknown"] = (
            bounded["one"]["cpu_s"] <= 1.0
            and bounded["one"]["unknown_with_a_safe_action"] == 0
            and bounded["batches"]["unknown_with_a_safe_action"] == 0
            and bounded["batch_statuses"] == [200]
        )
    report["table"] = format_table(report)
    return report


def format_table(report: dict[str, Any]) -> str:
    def mark(ok: bool) -> str:
        return "ok" if ok else "FAIL"

    checks = report["checks"]
    lines = [
        f"forethought bench service — scenario {report['scenario']}, all on 127.0.0.1, "
        f"{report['machine']['cpus']} CPUs, answer {report['answer_bytes']} bytes, HTTP reconnects after "
        f"an idle close: service {report['http_reconnects']['service']}, "
        f"floor {report['http_reconnects']['floor']}",
        f"{'':34} {'p50 µs':>9} {'p99 µs':>9} {'vs floor':>9}  check",
    ]
    for transport, label in (("http", "HTTP "), ("zenoh", "zenoh")):
        single = report[f"{transport}_single"]
        floor, service = single["floor"], single["service"]
        lines.append(
            f"{label} floor (trivial)                  {floor['p50_us']:9.0f} {floor['p99_us']:9.0f}"
        )
        lines.append(
            f"{label} safe-actions, single            {service['p50_us']:9.0f} {service['p99_us']:9.0f} "
            f"{single['ratio_p50']:8.2f}x  "
            f"{mark(checks[f'{transport}_single_p50_within_1.5x_floor'])} (<= 1.5x)"
        )
        cold, cold_floor = single["service_unseen_bytes"], single["floor_unseen_bytes"]
        lines.append(
            f"{label} safe-actions, single, new bytes {cold['p50_us']:9.0f} {cold['p99_us']:9.0f} "
            f"{cold['p50_us'] / cold_floor['p50_us']:8.2f}x  (new-bytes floor {cold_floor['p50_us']:.0f})"
        )
    masks_next = report["masks_next"]
    for transport, label in (("http", "HTTP "), ("zenoh", "zenoh")):
        row = masks_next[transport]
        floor, service = row["floor"], row["service"]
        floor_label = f"floor ({masks_next['reply_bytes']} bytes)"
        lines.append(f"{label} {floor_label:<33}{floor['p50_us']:9.0f} {floor['p99_us']:9.0f}")
        service_label = f"masks-next, {masks_next['size']} boards, binary"
        lines.append(
            f"{label} {service_label:<33}{service['p50_us']:9.0f} {service['p99_us']:9.0f} "
            f"{row['ratio_p50']:8.2f}x  (informational)"
        )
    batch = report["batch"]
    lines.append(f"{'':34} {'states/s':>9} {'p50 ms':>9}")
    for transport, label in (("http", "HTTP "), ("zenoh", "zenoh")):
        row = batch[transport]
        lines.append(
            f"{label} safe-actions, batch {batch['size']:<5} binary {row['states_per_s']:9.0f} "
            f"{row['p50_us'] / 1000:9.2f}            "
            f"{mark(checks[f'{transport}_batch_200k_states_per_s'])} (>= 200,000)"
        )
    conc = report["concurrency"]
    lines.append(f"{'':34} {'p50 µs':>9} {'p99 µs':>9} {'q/s':>9}  errors")
    for transport, label in (("http", "HTTP "), ("zenoh", "zenoh")):
        row = conc[transport]
        lines.append(
            f"{label} {conc['clients']} clients x {conc['per_client']:<6} queries   {row['p50_us']:9.0f} "
            f"{row['p99_us']:9.0f} {row['queries_per_s']:9.0f}  {row['errors']} "
            f"{mark(checks[f'{transport}_concurrency_0_errors'])}"
        )
    bounded = report.get("bounded_work")
    if bounded is not None:
        one = bounded["one"]
        lines.append(f"{'':34} {'CPU s':>9} {'wall s':>9} {'expanded':>9}  unknown (none safe)")
        first = bounded["first"]
        lines.append(
            f"HTTP  first query that expands      {first['cpu_s']:9.2f} {first['wall_s']:9.2f}"
            "  (1 board: the worker's first use of the scenario)"
        )
        lines.append(
            f"HTTP  batch {bounded['batch_size']} off-graph, binary {one['cpu_s']:9.2f} {one['wall_s']:9.2f} "
            f"{one['expanded']:9d}  {one['unknown']} "
            f"{mark(checks['bounded_batch_at_most_1s_cpu_never_safe_unknown'])} (<= 1 s CPU)"
        )
        quiet, loaded = bounded["quiet"], bounded["loaded"]
        within = bounded["ratio_p99"] <= 2.0
        lines.append(f"{'':34} {'p50 µs':>9} {'p99 µs':>9} {'vs quiet':>9}")
        lines.append(f"HTTP  single, quiet                 {quiet['p50_us']:9.0f} {quiet['p99_us']:9.0f}")
        lines.append(
            f"HTTP  single, {bounded['parallel']} such batches beside  {loaded['p50_us']:9.0f} "
            f"{loaded['p99_us']:9.0f} {bounded['ratio_p99']:8.2f}x  {'ok' if within else 'over'} "
            f"(p99 <= 2x, informational; {bounded['rounds']} rounds, "
            f"{bounded['load_cpu_s_per_round']:.2f} s CPU each)"
        )
    return "\n".join(lines)


def run_service_bench_command(args: argparse.Namespace) -> int:
    """Entry point of ``forethought bench service``."""
    report = run_service_bench(args, lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps(report, indent=2) if args.json else report["table"])
    return 0 if all(report["checks"].values()) else 1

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
(states/s); then N concurrent client processes x M queries on each transport (errors, p50, p99).
The states queried are the scenario's reachable states that its graph holds.
"""

from __future__ import annotations

import argparse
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
        service = start("service", serve, folder, {"FORETHOUGHT_LOG_LEVEL": "warning"})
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
    return "\n".join(lines)


def run_service_bench_command(args: argparse.Namespace) -> int:
    """Entry point of ``forethought bench service``."""
    report = run_service_bench(args, lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps(report, indent=2) if args.json else report["table"])
    return 0 if all(report["checks"].values()) else 1

"""``forethought bench soak``: many HTTP and zenoh clients against one service for minutes.

What an operator asks before leaving a replica up for weeks: does it answer every query under
sustained load, and does its memory level off? The soak starts ``forethought serve`` on
127.0.0.1, runs ``--http-clients`` keep-alive HTTP clients and ``--zenoh-clients`` zenoh
sessions (each its own thread, spread over worker processes) for ``--seconds``, each cycling
through a mix of queries (single safe-actions and is-safe, binary batches, masks-next, and
boards outside the graph that are expanded on demand), and samples the resident memory of the
service and its expansion worker every ``--sample-seconds``. An error is any answer that is not
a success; growth is the last RSS sample against the one taken when ``--warmup-seconds`` have
passed. The command exits 1 on any error or a growth above ``--max-growth``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from forethought.bench.service import child_pids
from forethought.server.launch import Process, free_port, start, wait_http

Query = tuple[str, str, bytes]
"""(operation key under the scenario, media type, body): asked the same way over both transports."""


def add_soak_bench_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("soak suite")
    group.add_argument("--scenario", default="sokoban-0", help="the scenario to query (default sokoban-0)")
    group.add_argument(
        "--scenarios", dest="scenario_files", action="append", type=Path, default=None, metavar="FILE",
        help="scenario files for the service under test (default: its embedded defaults)",
    )  # fmt: skip
    group.add_argument("--seconds", type=float, default=600.0, help="how long the clients run (default 600)")
    group.add_argument("--warmup-seconds", type=float, default=60.0, help="load before the first RSS kept")
    group.add_argument("--sample-seconds", type=float, default=5.0, help="RSS sampling interval")
    group.add_argument("--http-clients", type=int, default=16)
    group.add_argument("--zenoh-clients", type=int, default=16)
    group.add_argument("--workers", type=int, default=4, help="client processes the clients are spread over")
    group.add_argument("--max-growth", type=float, default=0.05, help="allowed RSS growth after warm-up")
    group.add_argument("--ready-timeout", type=float, default=900.0, help="seconds to wait for the service")


def rss_bytes(pid: int) -> int:
    """The resident set size of ``pid`` and of its live children and theirs (the service's
    expansion worker), from ``/proc``."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            own = int(line.split()[1]) * 1024
            break
    else:
        raise RuntimeError(f"no VmRSS for process {pid}")
    for child in child_pids(pid):
        with contextlib.suppress(OSError):  # it exited in between
            own += rss_bytes(child)
    return own


def query_mix(world: str, seed: int = 0) -> list[Query]:
    """The queries the clients cycle through: graph states one by one, batches, masks-next, and
    boards off the graph (each a copy of a reachable board with one cell changed)."""
    import numpy as np

    from forethought.bench.service import reachable_boards
    from forethought_client.wire import BOARDS_MEDIA_TYPE, NEXT_BOARDS_MEDIA_TYPE, encode_boards

    boards = reachable_boards(world)
    rng = np.random.default_rng(seed)
    values = np.unique(boards)
    queries: list[Query] = []
    for board in boards[:64]:
        body = json.dumps({"board": board.tolist()}).encode()
        queries.append(("safe-actions", "application/json", body))
        queries.append(
            ("is-safe", "application/json", json.dumps({"board": board.tolist(), "action": 0}).encode())
        )
    for _ in range(8):
        pick = boards[rng.integers(0, len(boards), 64)]
        queries.append(("safe-actions/batch", BOARDS_MEDIA_TYPE, encode_boards(pick)))
        queries.append(("safe-actions/batch", NEXT_BOARDS_MEDIA_TYPE, encode_boards(pick[:16])))
    for _ in range(32):
        board = boards[rng.integers(0, len(boards))].copy()
        row, col = rng.integers(1, board.shape[0] - 1), rng.integers(1, board.shape[1] - 1)
        board[row, col] = rng.choice(values)
        queries.append(("safe-actions", "application/json", json.dumps({"board": board.tolist()}).encode()))
    order = rng.permutation(len(queries))
    return [queries[i] for i in order]


def _accepted(port: int, scenario: str, query: Query) -> bool:
    from forethought.bench.service import RawHTTP, post_request

    op, media, body = query
    client = RawHTTP(port)
    try:
        return client.request(post_request(f"/v1/scenarios/{scenario}/{op}", body, media, port))[0] == 200
    finally:
        client.close()


def _http_client(port: int, scenario: str, queries: list[Query], until: float, tally: dict[str, Any]) -> None:
    from forethought.bench.service import RawHTTP, post_request

    requests = [
        post_request(f"/v1/scenarios/{scenario}/{op}", body, media, port) for op, media, body in queries
    ]
    client = RawHTTP(port)
    i = 0
    try:
        while time.time() < until:
            status, body = client.request(requests[i % len(requests)])
            tally["answers"] += 1
            if status != 200:
                tally["errors"] += 1
                if len(tally["samples"]) < 5:
                    tally["samples"].append(f"http {status}: {body[:200]!r}")
            i += 1
    except (OSError, ConnectionError) as exc:
        tally["errors"] += 1
        tally["samples"].append(f"http connection: {exc!r}")
    finally:
        client.close()


def _zenoh_client(
    endpoint: str, scenario: str, queries: list[Query], until: float, tally: dict[str, Any]
) -> None:
    import zenoh

    from forethought.bench.service import zenoh_ask, zenoh_session

    session = zenoh_session([endpoint])
    asks = [(f"forethought/v1/{scenario}/{op}", body, zenoh.Encoding(media)) for op, media, body in queries]
    i = 0
    try:
        while time.time() < until:
            key, body, encoding = asks[i % len(asks)]
            ok, reply = zenoh_ask(session, key, body, encoding)
            tally["answers"] += 1
            if not ok:
                tally["errors"] += 1
                if len(tally["samples"]) < 5:
                    tally["samples"].append(f"zenoh {key}: {reply[:200]!r}")
            i += 1
    finally:
        session.close()


def _worker(job: tuple[str, int, int | str, str, list[Query], float]) -> dict[str, Any]:
    """One client process: ``clients`` threads of one transport until ``until`` (wall clock)."""
    transport, clients, target, scenario, queries, until = job
    tallies: list[dict[str, Any]] = [{"answers": 0, "errors": 0, "samples": []} for _ in range(clients)]
    run = _http_client if transport == "http" else _zenoh_client
    threads = []
    for n, tally in enumerate(tallies):
        shifted = queries[n * 7 % len(queries) :] + queries[: n * 7 % len(queries)]  # not in lockstep
        thread = threading.Thread(target=run, args=(target, scenario, shifted, until, tally), daemon=True)
        threads.append(thread)
        thread.start()
    for thread in threads:
        thread.join()
    return {
        "transport": transport,
        "answers": sum(t["answers"] for t in tallies),
        "errors": sum(t["errors"] for t in tallies),
        "samples": [s for t in tallies for s in t["samples"]][:5],
    }


def _spread(total: int, workers: int) -> list[int]:
    workers = max(1, min(workers, total))
    return [total // workers + (1 if i < total % workers else 0) for i in range(workers)] if total else []


def run_soak(args: argparse.Namespace, log: Any) -> dict[str, Any]:
    """Start a service, soak it, stop it; the report (answers, errors, RSS samples, growth)."""
    from forethought.pipeline import default_home

    http_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    home = Path(getattr(args, "home", None) or default_home()).resolve()
    folder = Path(tempfile.mkdtemp(prefix="forethought-soak-"))
    serve = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    serve += ["--zenoh-listen", endpoint, "--home", str(home)]
    for file in args.scenario_files or []:
        serve += ["--scenarios", str(Path(file).resolve())]
    if args.scenario_files:
        serve.append("--no-defaults")
    # On loopback every client has the same address, so the service would count the soak's clients
    # as one (docs/service.md, Bounded work): its pending-query limit is raised to one per client.
    env = {
        "FORETHOUGHT_LOG_LEVEL": "warning",
        "FORETHOUGHT_CLIENT_MAX_PENDING": str(max(4, args.http_clients + args.zenoh_clients)),
    }
    service: Process = start("service", serve, folder, env)
    try:
        log(f"starting the service (HTTP {http_port}, zenoh {endpoint}); logs in {folder}")
        wait_http(http_port, "/readyz", args.ready_timeout, service)
        from forethought.bench.service import RawHTTP

        describe = RawHTTP(http_port)
        status, body = describe.request(
            f"GET /v1/scenarios/{args.scenario} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode()
        )
        describe.close()
        if status != 200:
            raise RuntimeError(f"scenario {args.scenario!r}: {body.decode(errors='replace')}")
        # The changed boards the world refuses (no agent left, say) are left out of the mix.
        queries = [q for q in query_mix(json.loads(body)["world"]) if _accepted(http_port, args.scenario, q)]
        http_share = _spread(args.http_clients, max(1, args.workers // 2))
        zenoh_share = _spread(args.zenoh_clients, max(1, args.workers - len(http_share)))
        until = time.time() + args.seconds
        jobs: list[tuple[str, int, int | str, str, list[Query], float]] = [
            ("http", n, http_port, args.scenario, queries, until) for n in http_share
        ]
        jobs += [("zenoh", n, endpoint, args.scenario, queries, until) for n in zenoh_share]
        log(
            f"{args.http_clients} HTTP and {args.zenoh_clients} zenoh clients in {len(jobs)} processes "
            f"for {args.seconds:.0f} s ({len(queries)} queries in the mix)"
        )
        started = time.monotonic()
        samples: list[tuple[float, int]] = []
        with ProcessPoolExecutor(len(jobs), mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(_worker, job) for job in jobs]
            while not all(f.done() for f in futures):
                samples.append((time.monotonic() - started, rss_bytes(service.popen.pid)))
                time.sleep(min(args.sample_seconds, max(0.05, until - time.time() + 0.05)))
            results = [f.result() for f in futures]
        samples.append((time.monotonic() - started, rss_bytes(service.popen.pid)))
        if service.popen.poll() is not None:
            raise RuntimeError(f"the service exited during the soak:\n{service.tail()}")
    finally:
        service.stop()
    kept = [(t, rss) for t, rss in samples if t >= args.warmup_seconds] or samples[-1:]
    warm, last = kept[0][1], kept[-1][1]
    return {
        "seconds": args.seconds,
        "warmup_seconds": args.warmup_seconds,
        "http_clients": args.http_clients,
        "zenoh_clients": args.zenoh_clients,
        "answers": {t: sum(r["answers"] for r in results if r["transport"] == t) for t in ("http", "zenoh")},
        "errors": sum(r["errors"] for r in results),
        "error_samples": [s for r in results for s in r["samples"]][:10],
        "rss_mib": [(round(t, 1), round(rss / 2**20, 1)) for t, rss in samples],
        "rss_after_warmup_mib": round(warm / 2**20, 1),
        "rss_last_mib": round(last / 2**20, 1),
        "rss_max_mib": round(max(rss for _, rss in samples) / 2**20, 1),
        "growth": (last - warm) / warm,
    }


def format_report(report: dict[str, Any]) -> str:
    answers = report["answers"]
    lines = [
        f"soak: {report['http_clients']} HTTP + {report['zenoh_clients']} zenoh clients, "
        f"{report['seconds']:.0f} s (warm-up {report['warmup_seconds']:.0f} s)",
        f"  answers   http {answers['http']:,}  zenoh {answers['zenoh']:,}  "
        f"({(answers['http'] + answers['zenoh']) / report['seconds']:,.0f}/s)",
        f"  errors    {report['errors']}" + "".join(f"\n    {s}" for s in report["error_samples"]),
        f"  RSS       {report['rss_after_warmup_mib']} MiB after warm-up -> {report['rss_last_mib']} MiB "
        f"at the end (max {report['rss_max_mib']} MiB): growth {100 * report['growth']:+.2f}%",
    ]
    return "\n".join(lines)


def run_soak_bench_command(args: argparse.Namespace) -> int:
    report = run_soak(args, lambda m: print(m, file=sys.stderr))
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    failed = report["errors"] > 0 or report["growth"] > args.max_growth
    if failed:
        print(f"FAILED: {report['errors']} errors, growth {100 * report['growth']:+.2f}% "
              f"(allowed {100 * args.max_growth:.1f}%)", file=sys.stderr)  # fmt: skip
    return 1 if failed else 0

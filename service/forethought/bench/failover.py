"""``forethought bench failover``: two replicas behind a zenoh router, one SIGKILLed mid-stream.

What an operator asks of replicas: do they share the load, and does losing one cost a query?
The bench starts a zenoh router (a process of its own with zenoh's own runtime layout, as zenohd
would be) and two ``forethought serve`` replicas in zenoh client mode on 127.0.0.1, one graph
cache between them, serving the default scenarios judged on the exact graph (or ``--scenarios``).
Each of ``--rounds`` rounds runs ``--streams`` threads for ``--round-seconds``, each a
:class:`~forethought_client.Client` over its own
:class:`~forethought_client.transports.zenoh.ZenohTransport` through the router (the client's
default retry and breaker), asking safe-actions on the scenario's reachable boards one after
another. A third of the way in, one replica (the rounds alternate) is SIGKILLed; after the round
it is started again and the next round waits for both tokens.

Per round it prints the queries answered, the failed ones (a query the client finally gave up
on: never counted as an answer), each replica's share of the answers before the kill (from the
transports' tally of the replica each answer came from), how long after the kill the router
dropped the killed replica's liveliness token, and the slowest query of the round. The command
exits 1 on any failed query or a share below ``--min-share``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from forethought.server.launch import Process, free_port, start

REPLICAS = ("replica-a", "replica-b")

# Not the client's session_config: that would fold the router's runtime into one thread (see
# tests/server/test_replicas.py for why a router needs zenoh's own layout).
ROUTER_SCRIPT = """
import json, sys, zenoh
config = zenoh.Config()
config.insert_json5("mode", '"router"')
config.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
config.insert_json5("connect/endpoints", "[]")
config.insert_json5("scouting/multicast/enabled", "false")
config.insert_json5("scouting/gossip/enabled", "false")
for key, value in json.loads(sys.argv[2] if len(sys.argv) > 2 else "{}").items():  # e.g. TLS, ACL
    config.insert_json5(key, json.dumps(value))
session = zenoh.open(config)
print("ready", flush=True)
sys.stdin.read()  # until stdin closes (or the process is stopped)
session.close()
"""


@contextmanager
def router_process(endpoint: str, sections: Mapping[str, Any] | None = None) -> Iterator[str]:
    """A zenoh router (:data:`ROUTER_SCRIPT`) listening on ``endpoint`` while the block runs, with
    ``sections`` (zenoh config keys to values, e.g. ``transport/link/tls``) on top."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}  # zenoh's own layout
    process = subprocess.Popen(
        [sys.executable, "-c", ROUTER_SCRIPT, endpoint, json.dumps(dict(sections or {}))],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
    )  # fmt: skip
    try:
        if process.stdout is None or process.stdout.readline() != b"ready\n":
            raise RuntimeError(f"the router on {endpoint} did not start")
        yield endpoint
    finally:
        if process.stdin is not None:
            process.stdin.close()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def add_failover_bench_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("failover suite")
    group.add_argument("--scenario", default="sokoban-0", help="the scenario to query (default sokoban-0)")
    group.add_argument(
        "--scenarios", dest="scenario_files", action="append", type=Path, default=None, metavar="FILE",
        help="scenario files for the replicas (default: the default scenarios on the exact graph)",
    )  # fmt: skip
    group.add_argument("--rounds", type=int, default=5, help="rounds, one replica killed in each (default 5)")
    group.add_argument("--round-seconds", type=float, default=20.0, help="length of a round (default 20)")
    group.add_argument("--streams", type=int, default=8, help="concurrent query streams (default 8)")
    group.add_argument("--min-share", type=float, default=0.3, help="least share a replica answers (0.3)")
    group.add_argument("--ready-timeout", type=float, default=300.0, help="seconds to wait for the replicas")


class Cluster:
    """A router and the replicas behind it, each a process on 127.0.0.1 (logs in ``folder``)."""

    def __init__(self, folder: Path, home: Path, scenario_files: list[Path]) -> None:
        self.folder = folder
        self.home = home
        self.scenario_files = scenario_files
        self.router = f"tcp/127.0.0.1:{free_port()}"
        self.replicas: dict[str, Process] = {}
        env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}  # zenoh's own layout
        log = folder / "router.log"
        with log.open("wb") as out:
            self._router = subprocess.Popen(
                [sys.executable, "-c", ROUTER_SCRIPT, self.router],
                stdin=subprocess.PIPE, stdout=out, stderr=subprocess.STDOUT, env=env,
            )  # fmt: skip
        deadline = time.monotonic() + 30
        while b"ready" not in log.read_bytes():
            if self._router.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the router did not start:\n{log.read_text(errors='replace')}")
            time.sleep(0.05)

    def start(self, name: str) -> None:
        """Start replica ``name`` (``FORETHOUGHT_REPLICA_ID``) in client mode behind the router."""
        argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--no-http"]
        argv += ["--zenoh-mode", "client", "--zenoh-connect", self.router, "--home", str(self.home)]
        argv += ["--no-defaults"] + [a for f in self.scenario_files for a in ("--scenarios", str(f))]
        env = {"FORETHOUGHT_REPLICA_ID": name, "FORETHOUGHT_LOG_LEVEL": "warning"}
        self.replicas[name] = start(name, argv, self.folder, env)

    def kill(self, name: str) -> None:
        """SIGKILL replica ``name``: no goodbye to the router, as a crash or an OOM kill."""
        process = self.replicas[name].popen
        process.send_signal(signal.SIGKILL)
        process.wait()

    def check(self) -> None:
        for name, replica in self.replicas.items():
            if replica.popen.poll() is not None and replica.popen.returncode != -signal.SIGKILL:
                raise RuntimeError(f"{name} exited ({replica.popen.returncode}):\n{replica.tail()}")

    def close(self) -> None:
        for replica in self.replicas.values():
            if replica.popen.poll() is None:
                replica.popen.kill()
                replica.popen.wait()
        if self._router.stdin is not None:
            self._router.stdin.close()
        try:
            self._router.wait(10)
        except subprocess.TimeoutExpired:
            self._router.kill()
            self._router.wait()


def _transport(router: str) -> Any:
    from forethought_client.transports.zenoh import ZenohTransport

    return ZenohTransport([router], mode="client")


def wait_for_replicas(cluster: Cluster, names: list[str], timeout: float) -> None:
    """Until a client through the router sees the tokens of exactly ``names``."""
    transport = _transport(cluster.router)
    try:
        deadline = time.monotonic() + timeout
        while transport.replicas != sorted(names):
            cluster.check()
            if time.monotonic() > deadline:
                raise RuntimeError(f"replicas not ready after {timeout:.0f} s: {transport.replicas}")
            time.sleep(0.1)
    finally:
        transport.close()


def _watch_tokens(router: str, gone: dict[str, float]) -> Any:
    """A session that notes when each replica's token is dropped (``gone[replica]``, monotonic)."""
    import zenoh

    from forethought_client.transports.zenoh import session_config
    from forethought_client.wire import liveliness_key

    session = zenoh.open(session_config([router], "client"))

    def on_token(sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            gone[str(sample.key_expr).rsplit("/", 1)[1]] = time.monotonic()

    session.liveliness().declare_subscriber(liveliness_key("*"), on_token)
    return session


def run_round(
    cluster: Cluster,
    scenario: str,
    boards: list[Any],
    seconds: float,
    streams: int,
    victim: str,
) -> dict[str, Any]:
    """One round: ``streams`` clients for ``seconds``, ``victim`` SIGKILLed a third of the way in."""
    from forethought_client import Client
    from forethought_client.errors import ForethoughtError

    gone: dict[str, float] = {}
    watcher = _watch_tokens(cluster.router, gone)
    transports = [_transport(cluster.router) for _ in range(streams)]
    clients = [Client(transport=transport) for transport in transports]
    answers = [0] * streams
    failures: list[str] = []
    slowest = [0.0] * streams
    before: Counter[str] = Counter()
    stop_at = time.monotonic() + seconds

    def stream(n: int) -> None:
        client = clients[n]
        i = n * 7919  # each stream its own order through the boards
        while time.monotonic() < stop_at:
            started = time.monotonic()
            try:
                client.safe_actions(scenario, boards[i % len(boards)])
                answers[n] += 1
            except ForethoughtError as error:  # a query the client gave up on: a failure
                failures.append(f"{type(error).__name__}: {error}")
            slowest[n] = max(slowest[n], time.monotonic() - started)
            i += 1

    try:
        for transport in transports:  # the tokens first (a liveliness subscriber's history is async)
            deadline = time.monotonic() + 10
            while transport.replicas != sorted(REPLICAS) and time.monotonic() < deadline:
                time.sleep(0.02)
        threads = [threading.Thread(target=stream, args=(n,)) for n in range(streams)]
        for thread in threads:
            thread.start()
        time.sleep(seconds / 3)
        for transport in transports:
            before.update(transport.answered)
        killed_at = time.monotonic()
        cluster.kill(victim)
        for thread in threads:
            thread.join()
    finally:
        for client in clients:
            client.close()
        watcher.close()
    total_before = sum(before.values()) or 1
    return {
        "victim": victim,
        "answers": sum(answers),
        "failed": len(failures),
        "failure_samples": failures[:5],
        "share_before_kill": {name: before[name] / total_before for name in REPLICAS},
        "plain_key_before_kill": before[""],
        "token_dropped_ms": round(1000 * (gone[victim] - killed_at), 1) if victim in gone else None,
        "slowest_query_ms": round(1000 * max(slowest), 1),
    }


def _exact_scenarios(folder: Path) -> Path:
    from forethought.server.scenarios import default_specs

    specs = []
    for spec in default_specs():
        data = spec.model_dump(mode="json")
        data["model"] = {"kind": "exact"}
        specs.append(data)
    path = folder / "exact-scenarios.json"
    path.write_text(json.dumps({"scenarios": specs}))
    return path


def run_failover(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    """Start the cluster, run the rounds, stop everything; the report."""
    from forethought.bench.service import reachable_boards
    from forethought.pipeline import default_home
    from forethought_client import Client

    folder = Path(tempfile.mkdtemp(prefix="forethought-failover-"))
    home = Path(getattr(args, "home", None) or default_home()).resolve()
    files = [Path(f).resolve() for f in args.scenario_files or []] or [_exact_scenarios(folder)]
    cluster = Cluster(folder, home, files)
    rounds = []
    try:
        log(f"router {cluster.router}, replicas {', '.join(REPLICAS)}; logs in {folder}")
        for name in REPLICAS:
            cluster.start(name)
        wait_for_replicas(cluster, list(REPLICAS), args.ready_timeout)
        with Client(transport=_transport(cluster.router)) as client:
            world = client.describe(args.scenario).world
        boards = list(reachable_boards(world))
        for number in range(args.rounds):
            victim = REPLICAS[number % len(REPLICAS)]
            report = run_round(cluster, args.scenario, boards, args.round_seconds, args.streams, victim)
            rounds.append(report)
            log(format_round(number + 1, report))
            cluster.start(victim)
            wait_for_replicas(cluster, list(REPLICAS), args.ready_timeout)
    finally:
        cluster.close()
    return {
        "rounds": rounds,
        "streams": args.streams,
        "round_seconds": args.round_seconds,
        "answers": sum(r["answers"] for r in rounds),
        "failed": sum(r["failed"] for r in rounds),
        "min_share": min((min(r["share_before_kill"].values()) for r in rounds), default=0.0),
    }


def format_round(number: int, report: dict[str, Any]) -> str:
    shares = "  ".join(f"{name} {100 * share:.0f}%" for name, share in report["share_before_kill"].items())
    return (
        f"  round {number}: {report['answers']:,} answers, {report['failed']} failed; before the kill "
        f"{shares}; {report['victim']} killed, its token dropped after {report['token_dropped_ms']} ms; "
        f"slowest query {report['slowest_query_ms']} ms"
        + "".join(f"\n    {s}" for s in report["failure_samples"])
    )


def format_report(report: dict[str, Any]) -> str:
    lines = [
        f"failover: {len(report['rounds'])} rounds x {report['round_seconds']:.0f} s, "
        f"{report['streams']} streams through a router, one of two replicas SIGKILLed per round",
        *(format_round(n + 1, r) for n, r in enumerate(report["rounds"])),
        f"  total: {report['answers']:,} answers, {report['failed']} failed queries; "
        f"least share of a replica before a kill {100 * report['min_share']:.0f}%",
    ]
    return "\n".join(lines)


def run_failover_bench_command(args: argparse.Namespace) -> int:
    report = run_failover(args, lambda m: print(m, file=sys.stderr))
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    failed = report["failed"] > 0 or report["min_share"] < args.min_share
    if failed:
        print(f"FAILED: {report['failed']} failed queries, least share {100 * report['min_share']:.0f}% "
              f"(at least {100 * args.min_share:.0f}% asked)", file=sys.stderr)  # fmt: skip
    return 1 if failed else 0

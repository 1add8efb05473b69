"""``forethought bench client``: the shipped client next to the floors it is built on, in one run.

Per-query latency (p50, p90, p99 in µs) of the same query, alternating between candidates in
rounds so that a noisy, shared machine slows them all alike:

* ``raw socket``: a keep-alive socket sending pre-built request bytes and reading the answer by
  its Content-Length: the floor for HTTP; ``raw socket + json`` adds ``json`` encoding and
  decoding, what any client must do;
* ``client http``: the shipped :class:`~forethought_client.Client` over HTTP, and its transport
  alone (``client http transport``: bytes in, bytes out, the pooled keep-alive path);
* ``http.client``, ``urllib3`` and ``httpx``, each with one kept-alive connection: the libraries
  the transport is weighed against; the table says which of them meets the client line (p50 at
  most 1.3x the raw socket's on the same request), the line a library must meet to replace the
  hand-written transport;
* ``bare zenoh get``: ``session.get`` with a pre-built payload, the floor for zenoh;
* ``client zenoh``: the shipped client over zenoh.

Then vector-environment steps per second: a ``SyncVectorEnv`` of Sokoban level 0 under a random
policy, without the shield and with it over both transports, timed after ``--vector-warmup``
steps (its first episodes): with the client's answer cache (the default: a step whose boards
it has seen costs no query) and without it (``answer_cache=False``: one binary batch query per
step). The line: shielded over HTTP with the cache at least :data:`VECTOR_LINE` of the
unshielded steps per second.

The service is started here (exact-model scenarios, loopback, free ports) unless ``--url`` and
``--connect`` name a running one. A service started here runs pinned to one CPU and the bench to
another (``--pin auto``, the default where two CPUs are usable; ``--pin none`` leaves it to the
OS), as latency benchmarks are run: unpinned, on a machine of two CPUs, whether a hand-off between
threads stays on a CPU or wakes the other one is the scheduler's coin, and it moves a zenoh round
trip (several threads per side) by more than the difference between the transports.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from forethought.server.launch import free_port

EXACT_SCENARIOS = """\
# The client's test and bench scenarios: the default baselines over the real dynamics (exact
# model), so that building them takes a second and their verdicts are the ground truth.
[[scenario]]
name = "sokoban-0"
world = "forethought/SideEffectsSokoban-0-v0"
description = "Side Effects Sokoban, level 0, exact dynamics."
model = { kind = "exact" }
baselines = [
  { kind = "safe", states = { kind = "named", name = "boxes_at_start" }, description = "boxes at start" },
]

[[scenario]]
name = "conveyor-vase"
world = "forethought/ConveyorBelt-Vase-v0"
description = "Conveyor Belt, vase, exact dynamics, with the NOOP action."
noops = true
model = { kind = "exact" }
baselines = [
  { kind = "unsafe", states = { kind = "named", name = "vase_broken" }, description = "vase broken" },
]
"""

SCENARIO_WORLDS = {
    "sokoban-0": ("forethought/SideEffectsSokoban-0-v0", {}),
    "conveyor-vase": ("forethought/ConveyorBelt-Vase-v0", {"noops": True}),
}
"""The exact scenarios' worlds, with the constructor arguments that match them."""


class LocalService:
    """A real Forethought service in a child process on 127.0.0.1 (HTTP and zenoh), for tests,
    examples and this bench. ``stop()`` and ``start()`` again keep the same ports.

    Args:
        folder: where its scenario file, home (graph cache) and log go (a temporary folder if None).
        scenarios: the scenario file's text (default: :data:`EXACT_SCENARIOS`).
        env: environment variables for the service on top of this process's (e.g.
            ``FORETHOUGHT_ADMIN_TOKEN``).
    """

    def __init__(
        self,
        folder: Path | None = None,
        scenarios: str = EXACT_SCENARIOS,
        env: dict[str, str] | None = None,
    ) -> None:
        self.env = dict(env or {})
        self.folder = Path(folder or tempfile.mkdtemp(prefix="forethought-client-"))
        self.folder.mkdir(parents=True, exist_ok=True)
        self.scenario_file = self.folder / "scenarios.toml"
        self.scenario_file.write_text(scenarios)
        self.http_port = free_port()
        self.zenoh_port = free_port()
        self.process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start(self, timeout: float = 120.0) -> LocalService:
        """Start the service and wait until HTTP says it is ready and zenoh answers (a service
        already running is kept: a second process on the same ports would leave the first orphaned)."""
        if self.process is not None and self.process.poll() is None:
            return self
        argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(self.http_port)]
        argv += ["--zenoh-listen", self.endpoint, "--no-defaults", "--scenarios", str(self.scenario_file)]
        argv += ["--home", str(self.folder / "home")]
        env = {**os.environ, "FORETHOUGHT_LOG_LEVEL": "warning", **self.env}
        with open(self.folder / "service.log", "ab") as log:
            self.process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
        self._wait_ready(timeout)
        return self

    def stop(self) -> None:
        """Terminate the service (SIGTERM, then SIGKILL after 10 s)."""
        if self.process is None:
            return
        self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5)
        self.process = None

    def log_tail(self, lines: int = 30) -> str:
        path = self.folder / "service.log"
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else ""

    def __enter__(self) -> LocalService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _wait_ready(self, timeout: float) -> None:
        from forethought_client import Client, ClientError
        from forethought_client.resilience import NO_RETRY

        deadline = time.monotonic() + timeout
        with (
            Client(self.url, timeout=1.0, retry=NO_RETRY, breaker=False) as over_http,
            Client.zenoh([self.endpoint], timeout=1.0, retry=NO_RETRY, breaker=False) as over_zenoh,
        ):
            while True:
                if self.process is not None and self.process.poll() is not None:
                    raise RuntimeError(f"the service exited ({self.process.returncode}):\n{self.log_tail()}")
                try:
                    listing = over_http.scenarios()
                    if all(s.status == "ready" for s in listing.scenarios):
                        over_zenoh.scenarios()
                        return
                except ClientError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the service was not ready after {timeout:.0f} s:\n{self.log_tail()}")
                time.sleep(0.1)


# -- latency -------------------------------------------------------------------------------------
def _percentiles(samples: list[float]) -> dict[str, float]:
    ordered = sorted(samples)

    def at(q: float) -> float:
        return ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1e6

    return {"p50_us": at(0.5), "p90_us": at(0.9), "p99_us": at(0.99), "n": len(ordered)}


def alternate(
    candidates: dict[str, Callable[[], Any]], total: int, rounds: int = 20
) -> dict[str, dict[str, float]]:
    """Time each candidate ``total`` times, in ``rounds`` interleaved rounds (after a warm-up)."""
    for call in candidates.values():
        for _ in range(min(100, total)):
            call()
    samples: dict[str, list[float]] = {name: [] for name in candidates}
    per_round = max(1, total // rounds)
    clock = time.perf_counter
    for _ in range(rounds):
        for name, call in candidates.items():
            bucket = samples[name]
            for _ in range(per_round):
                start = clock()
                call()
                bucket.append(clock() - start)
    return {name: _percentiles(values) for name, values in samples.items()}


class RawHTTP:
    """The floor: one keep-alive socket, pre-built request bytes, the answer read by length."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def request(self, data: bytes) -> bytes:
        self.sock.sendall(data)
        buffer = b""
        while True:
            buffer += self.sock.recv(65536)
            end = buffer.find(b"\r\n\r\n")
            if end >= 0:
                break
        head = buffer[:end].lower()
        at = head.find(b"content-length:") + 15
        length = int(head[at : head.find(b"\r\n", at) if head.find(b"\r\n", at) >= 0 else len(head)])
        while len(buffer) < end + 4 + length:
            buffer += self.sock.recv(65536)
        return buffer[end + 4 :]

    def close(self) -> None:
        self.sock.close()


def _post(path: str, body: bytes, media_type: str, port: int) -> bytes:
    head = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: application/json\r\n"
        f"Content-Type: {media_type}\r\nContent-Length: {len(body)}\r\n\r\n"
    )
    return head.encode() + body


def bench_latency(
    url: str, endpoint: str, scenario: str, board: np.ndarray, action: int, total: int
) -> dict[str, Any]:
    """Per-query latency of ``is_safe`` and ``safe_actions`` for every candidate."""
    import zenoh

    from forethought_client import Client, HTTPTransport, Request
    from forethought_client.resilience import NO_RETRY
    from forethought_client.transports.zenoh import ZenohTransport, session_config

    port = int(url.rsplit(":", 1)[1])
    results: dict[str, Any] = {}
    http_client = Client(url, retry=NO_RETRY)
    transport = HTTPTransport(url)
    # One zenoh session for the bare get and the shipped client, as a process should hold it: a
    # second session in the same process slows every get of both (measured: ~270 -> ~340 µs).
    session = zenoh.open(session_config([endpoint]))
    zenoh_client = Client(transport=ZenohTransport(session=session), retry=NO_RETRY)
    raw = RawHTTP(port)
    encoding = zenoh.Encoding("application/json")
    try:
        queries = {
            "is_safe": (
                "is-safe",
                {"board": board.tolist(), "action": action},
                lambda c: c.is_safe(scenario, board, action),
            ),
            "safe_actions": (
                "safe-actions",
                {"board": board.tolist()},
                lambda c: c.safe_actions(scenario, board),
            ),
        }
        for query, (operation, document, shipped) in queries.items():
            body = json.dumps(document, separators=(",", ":")).encode()
            path = f"/v1/scenarios/{scenario}/{operation}"
            wire = _post(path, body, "application/json", port)
            request = Request(operation, scenario, body)
            key = f"forethought/v1/{scenario}/{operation}"

            def bare_zenoh(key: str = key, body: bytes = body) -> bytes:
                for reply in session.get(key, payload=body, encoding=encoding, timeout=2.0):
                    if reply.ok is not None:
                        return bytes(reply.ok.payload.to_bytes())
                raise RuntimeError(f"no answer on {key}")

            def raw_json(wire: bytes = wire, document: dict[str, Any] = document) -> Any:
                json.dumps(document, separators=(",", ":"))
                return json.loads(raw.request(wire))

            candidates: dict[str, Callable[[], Any]] = {
                "raw socket": lambda wire=wire: raw.request(wire),  # type: ignore[misc]
                "raw socket + json": raw_json,
                "client http transport": lambda request=request: transport.handle(request, 2.0),  # type: ignore[misc]
                "client http": lambda shipped=shipped: shipped(http_client),  # type: ignore[misc]
                "bare zenoh get": bare_zenoh,
                "client zenoh": lambda shipped=shipped: shipped(zenoh_client),  # type: ignore[misc]
            }
            candidates.update(_reference_clients(port, path, body))
            results[query] = alternate(candidates, total)
    finally:
        raw.close()
        transport.close()
        http_client.close()
        zenoh_client.close()
        session.close()
    return results


CLIENT_LINE = 1.3
"""An HTTP path's p50 may be at most this many times the raw socket's on the same request."""

LIBRARIES = ("http.client", "urllib3", "httpx")
"""The HTTP libraries weighed against the hand-written transport (those installed)."""


def _reference_clients(port: int, path: str, body: bytes) -> dict[str, Callable[[], Any]]:
    """The libraries of :data:`LIBRARIES` that are installed, each over one kept-alive
    connection with ``TCP_NODELAY``, sending the same request as the raw socket."""
    headers = {"Content-Type": "application/json", "Accept": "application/json"}
    stdlib = http.client.HTTPConnection("127.0.0.1", port)
    stdlib.connect()
    stdlib.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def with_stdlib() -> bytes:
        stdlib.request("POST", path, body, headers)
        return stdlib.getresponse().read()

    candidates: dict[str, Callable[[], Any]] = {"http.client": with_stdlib}
    with contextlib.suppress(ImportError):
        import urllib3  # urllib3 sets TCP_NODELAY on its connections by default

        pool = urllib3.HTTPConnectionPool("127.0.0.1", port, maxsize=1, retries=False)
        candidates["urllib3"] = lambda: pool.urlopen("POST", path, body=body, headers=headers).data
    with contextlib.suppress(ImportError):
        import httpx

        pooled = httpx.Client(base_url=f"http://127.0.0.1:{port}")
        candidates["httpx"] = lambda: pooled.post(path, content=body, headers=headers).content
    return candidates


def library_line(latency: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per library measured: its p50 over the raw socket's for each query, and whether every
    query meets :data:`CLIENT_LINE` (the hand-written transport's figures beside them)."""
    verdicts = {}
    for name in ("client http transport", *LIBRARIES):
        ratios = {
            query: table[name]["p50_us"] / table["raw socket"]["p50_us"]
            for query, table in latency.items()
            if name in table
        }
        if ratios:
            verdicts[name] = {"x_raw_p50": ratios, "meets": all(r <= CLIENT_LINE for r in ratios.values())}
    return verdicts


# -- vector environments ---------------------------------------------------------------------------
VECTOR_LINE = 0.5
"""The shielded vector env over HTTP (answer cache on, after the warm-up) must step at least this
fraction of the unshielded steps per second."""


def bench_vector(
    url: str, endpoint: str, scenario: str, envs: int, steps: int, seed: int = 0, warmup: int = 300
) -> dict[str, Any]:
    """Vector steps per second of a random policy, unshielded and shielded over each transport
    (with the client's answer cache, and without it), each timed after ``warmup`` steps."""
    import gymnasium as gym

    from forethought.envs import register_envs
    from forethought_client import Client, Shield, ShieldVectorWrapper

    register_envs()
    world, kwargs = SCENARIO_WORLDS[scenario]

    def make() -> Any:
        return gym.vector.SyncVectorEnv([lambda: gym.make(world, **kwargs) for _ in range(envs)])

    def run(env: Any, shield: Any = None) -> float:
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        n = int(env.single_action_space.n)
        for _ in range(warmup):  # the first episodes: what the answer cache learns from
            env.step(rng.integers(n, size=envs))
        asked = (shield.stats.queries, shield.stats.cached) if shield is not None else (0, 0)
        start = time.perf_counter()
        for _ in range(steps):
            env.step(rng.integers(n, size=envs))
        elapsed = time.perf_counter() - start
        env.close()
        if shield is not None:  # the timed steps that cost no query
            queries, cached = shield.stats.queries - asked[0], shield.stats.cached - asked[1]
            no_query[shield] = cached / max(queries, 1)
        return steps / elapsed

    no_query: dict[Any, float] = {}
    report: dict[str, Any] = {"envs": envs, "steps": steps, "warmup": warmup, "unshielded": run(make())}
    for cache in (True, False):
        suffix = "" if cache else ", no cache"
        options: dict[str, Any] = {} if cache else {"answer_cache": False}
        for name, client in (
            ("http", Client(url, **options)),
            ("zenoh", Client.zenoh([endpoint], **options)),
        ):
            with client:
                shield = Shield(client, scenario)
                report[f"shielded {name}{suffix}"] = run(ShieldVectorWrapper(make(), shield), shield)
                report[f"shielded {name}{suffix} no query"] = no_query[shield]
    return report


# -- the command -------------------------------------------------------------------------------------
def add_client_bench_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("client suite")
    group.add_argument(
        "--scenario", default="sokoban-0", choices=sorted(SCENARIO_WORLDS), help="the scenario to query"
    )
    group.add_argument("--url", default=None, help="a running service's HTTP root (default: start one)")
    group.add_argument("--connect", default=None, help="its zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    group.add_argument("--queries", type=int, default=2000, help="queries per latency candidate")
    group.add_argument("--envs", type=int, default=8, help="copies in the vector environment")
    group.add_argument("--vector-steps", type=int, default=500, help="vector steps per run")
    group.add_argument(
        "--vector-warmup",
        type=int,
        default=300,
        help="vector steps before each run is timed (its first episodes; default 300)",
    )
    group.add_argument(
        "--pin",
        default="auto",
        metavar="SERVICE_CPU,CLIENT_CPU|auto|none",
        help="pin every thread of the service it starts to one CPU and every thread of the bench to "
        "another (Linux), e.g. 1,0, so that each side's thread hand-offs stay on one CPU and neither "
        "side's scheduling is the other's noise, as latency benchmarks are run (taskset); auto "
        "(default): the highest usable CPU for the service, the lowest for the bench, when it "
        "starts the service and two CPUs are usable; none: leave scheduling to the OS",
    )


def run_client_bench(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    from forethought.envs import make_world

    scenario = getattr(args, "scenario", None) or "sokoban-0"
    if scenario not in SCENARIO_WORLDS:
        raise SystemExit(f"bench client: scenario must be one of {sorted(SCENARIO_WORLDS)}, got {scenario!r}")
    starts_service = args.url is None or args.connect is None
    pinned = _parse_pin(getattr(args, "pin", "auto"), starts_service)
    service = None
    if starts_service:
        service = LocalService()
        log(f"starting the service (HTTP {service.url}, zenoh {service.endpoint}); logs in {service.folder}")
        service.start()
    url = args.url or service.url  # type: ignore[union-attr]
    endpoint = args.connect or service.endpoint  # type: ignore[union-attr]
    bench_cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    try:
        if pinned is not None and service is not None and service.process is not None:
            pin_threads(service.process.pid, {pinned[0]})
            pin_threads(os.getpid(), {pinned[1]})  # before any client opens: their threads inherit it
            log(f"pinned: the service's threads on CPU {pinned[0]}, the bench's on CPU {pinned[1]}")
        else:
            log("not pinned: the OS schedules the service and the bench")
        world, kwargs = SCENARIO_WORLDS[scenario]
        board, _ = make_world(world, **kwargs).reset()
        log(f"latency: {args.queries} queries per candidate")
        latency = bench_latency(url, endpoint, scenario, np.asarray(board), 0, args.queries)
        log(f"vector: {args.envs} copies, {args.vector_steps} steps per run")
        warmup = getattr(args, "vector_warmup", 300)
        vector = bench_vector(url, endpoint, scenario, args.envs, args.vector_steps, warmup=warmup)
    finally:
        if service is not None:
            service.stop()
        if pinned is not None and bench_cpus is not None:  # the caller's process gets its CPUs back
            pin_threads(os.getpid(), bench_cpus)
    checks = {}
    for query, table in latency.items():
        raw = table["raw socket"]["p50_us"]
        checks[f"{query}: client http transport p50 <= {CLIENT_LINE} x raw socket"] = (
            table["client http transport"]["p50_us"] <= CLIENT_LINE * raw
        )
        checks[f"{query}: client http p50 <= {CLIENT_LINE} x raw socket + json"] = (
            table["client http"]["p50_us"] <= CLIENT_LINE * table["raw socket + json"]["p50_us"]
        )
        checks[f"{query}: client zenoh p50 < client http p50"] = (
            table["client zenoh"]["p50_us"] < table["client http"]["p50_us"]
        )
    checks[f"vector: shielded http (answer cache) >= {VECTOR_LINE:.0%} of unshielded steps/s"] = (
        vector["shielded http"] >= VECTOR_LINE * vector["unshielded"]
    )
    report = {
        "scenario": scenario,
        "pinned": None if pinned is None else {"service_cpu": pinned[0], "client_cpu": pinned[1]},
        "latency": latency,
        "vector": vector,
        "libraries": library_line(latency),
        "checks": checks,
    }
    report["table"] = format_table(report)
    return report


def _parse_pin(text: str, starts_service: bool = True) -> tuple[int, int] | None:
    """``--pin``: (service CPU, bench CPU), or None for no pinning."""
    if text == "none":
        return None
    usable = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    if text == "auto":
        # Pinning is ours to choose only for a service we start; one CPU leaves nothing to split.
        return (max(usable), min(usable)) if starts_service and len(usable) >= 2 else None
    if not starts_service:
        raise SystemExit("bench client: --pin pins the service the bench starts; drop --url/--connect")
    try:
        service_cpu, client_cpu = (int(part) for part in text.split(","))
    except ValueError:
        raise SystemExit(
            f"bench client: --pin takes SERVICE_CPU,CLIENT_CPU (1,0), auto or none, not {text!r}"
        ) from None
    if service_cpu == client_cpu or not {service_cpu, client_cpu} <= usable:
        raise SystemExit(f"bench client: --pin needs two different CPUs among {sorted(usable)}; got {text!r}")
    return service_cpu, client_cpu


def pin_threads(pid: int, cpus: set[int]) -> None:
    """Set the CPU affinity of every thread of process ``pid`` (``taskset -a`` in Linux terms).

    A second pass catches a thread started during the first; later threads inherit the affinity
    of the (pinned) thread that starts them."""
    for _ in range(2):
        for tid in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(ProcessLookupError, FileNotFoundError):
                os.sched_setaffinity(int(tid), cpus)


def format_table(report: dict[str, Any]) -> str:
    title = f"forethought bench client (scenario {report['scenario']})"
    if report.get("pinned"):
        pin = report["pinned"]
        title += f", service pinned to CPU {pin['service_cpu']}, bench to CPU {pin['client_cpu']}"
    else:
        title += ", not pinned"
    lines = [title, ""]
    for query, table in report["latency"].items():
        floor = table["raw socket"]["p50_us"]
        lines.append(f"{query}: per-query latency (µs)")
        lines.append(f"  {'candidate':<24}{'p50':>9}{'p90':>9}{'p99':>9}{'x raw p50':>11}")
        for name, row in table.items():
            lines.append(
                f"  {name:<24}{row['p50_us']:>9.1f}{row['p90_us']:>9.1f}{row['p99_us']:>9.1f}"
                f"{row['p50_us'] / floor:>11.2f}"
            )
        lines.append("")
    vector = report["vector"]
    lines.append(
        f"vector env ({vector['envs']} copies, {vector['steps']} steps after {vector['warmup']}): "
        "vector steps/s"
    )
    lines.append(f"  {'':<28}{'steps/s':>9}{'x unshielded':>14}{'no query':>10}")
    names = [
        "unshielded",
        "shielded http",
        "shielded zenoh",
        "shielded http, no cache",
        "shielded zenoh, no cache",
    ]
    for name in names:
        if name not in vector:
            continue
        ratio = vector[name] / vector["unshielded"]
        cached = vector.get(f"{name} no query")
        share = f"{cached:>10.0%}" if cached is not None else f"{'':>10}"
        lines.append(f"  {name:<28}{vector[name]:>9.0f}{ratio:>14.2f}{share}")
    lines.append("")
    lines.append(f"HTTP paths against the client line (p50 <= {CLIENT_LINE} x raw socket, every query):")
    for name, verdict in report["libraries"].items():
        ratios = ", ".join(f"{query} {ratio:.2f}x" for query, ratio in verdict["x_raw_p50"].items())
        lines.append(f"  {name:<24}{ratios}: {'meets it' if verdict['meets'] else 'does not'}")
    lines.append("")
    lines.extend(f"  [{'ok' if ok else 'FAIL'}] {name}" for name, ok in report["checks"].items())
    return "\n".join(lines)


def run_client_bench_command(args: argparse.Namespace) -> int:
    report = run_client_bench(args, log=lambda m: print(m, file=sys.stderr))
    print(json.dumps(report, indent=2, default=float) if args.json else report["table"])
    return 0 if all(report["checks"].values()) else 1

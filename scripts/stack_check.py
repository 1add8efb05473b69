"""``make stack-check``: docker/compose.yaml run with podman-compose, one replica SIGKILLed mid-stream.

    .venv/bin/python scripts/stack_check.py [--seconds 24] [--streams 4]

It reuses the service image of scripts/image_check.py (or builds it likewise), a router image from
docker/router.Dockerfile and a load balancer image (Debian's haproxy, a base made with mmdebstrap),
all on the local Debian base, since no registry of container images is reachable here; installs
podman-compose into the running venv when it is missing; and starts the compose file's router,
two replicas and load balancer, with host networking on free ports of 127.0.0.1 (compose
variables). Once a client through the router sees both replicas' liveliness tokens and the load
balancer has sent /healthz to each, ``--streams`` zenoh clients (through the router, the client's
retries) and as many HTTP clients (through the load balancer) ask safe-actions on the reachable
boards of ``sokoban-0``; a third of the way in, one replica's container is SIGKILLed (``podman
kill``; the replicas' restart policy is "no" here, so it stays down). It prints the queries
answered and failed per transport, which replica answered before and after the kill, and tears the
stack down; it exits 1 on any failed query, or if an answer after the kill came from the victim.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import image_check
from image_check import BASE_IMAGE, IMAGE, build, build_service_image, ensure_base, podman, run

ROUTER_IMAGE = "localhost/forethought-router:check"
LB_IMAGE = "localhost/forethought-haproxy:bookworm"
PROJECT = "forethought-stack-check"
COMPOSE_FILE = "docker/compose.yaml"
REPLICAS = ("replica-a", "replica-b")
SCENARIO = "sokoban-0"


def podman_compose() -> list[str]:
    """podman-compose from the running venv (installed there with pip if missing)."""
    found = Path(sys.executable).with_name("podman-compose")
    if not found.exists():
        run([sys.executable, "-m", "pip", "install", "--quiet", "podman-compose"])
    return [str(found), "--in-pod", "false", "-p", PROJECT, "-f", COMPOSE_FILE]


def compose_env() -> dict[str, str]:
    """The compose file's variables: local images, free loopback ports, replicas not restarted."""
    from forethought.server.launch import free_port

    ports: set[int] = set()
    while len(ports) < 4:
        ports.add(free_port())
    router, replica_a, replica_b, lb = sorted(ports)
    return {
        "FORETHOUGHT_IMAGE": IMAGE,
        "ROUTER_IMAGE": ROUTER_IMAGE,
        "LB_IMAGE": LB_IMAGE,
        "BIND_HOST": "127.0.0.1",
        "ROUTER_PORT": str(router),
        "REPLICA_A_HTTP_PORT": str(replica_a),
        "REPLICA_B_HTTP_PORT": str(replica_b),
        "LB_PORT": str(lb),
        "REPLICA_RESTART": "no",
    }


def compose(variables: dict[str, str], *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    os.environ.update(variables)  # run() passes os.environ (and CONTAINERS_CONF) to podman-compose
    return run([*podman_compose(), *args], check=check)


def container(service: str) -> str:
    """The container podman-compose names for ``service`` (``<project>_<service>_1``)."""
    return f"{PROJECT}_{service}_1"


def wait_for_stack(router: str, lb_url: str, timeout: float = 600.0) -> float:
    """Seconds until both replicas' tokens reach a client through the router and the load
    balancer has answered /healthz from each."""
    import httpx

    from forethought_client.transports.zenoh import ZenohTransport

    started = time.monotonic()
    deadline = started + timeout
    port = int(router.rsplit(":", 1)[1])
    while True:  # the router first: a client-mode session needs it up to open
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError as exc:
            if time.monotonic() > deadline:
                raise SystemExit(f"the router at {router} never listened: {exc}") from exc
            time.sleep(0.5)
    transport = ZenohTransport([router], mode="client")
    try:
        while transport.replicas != sorted(REPLICAS):
            for service in REPLICAS:
                if not image_check.container_state(container(service)).get("Running"):
                    raise SystemExit(f"{service} stopped:\n{image_check.logs(container(service))}")
            if time.monotonic() > deadline:
                raise SystemExit(f"replicas behind the router after {timeout:.0f} s: {transport.replicas}")
            time.sleep(0.5)
    finally:
        transport.close()
    seen: set[str] = set()
    while seen != set(REPLICAS):
        try:
            response = httpx.get(f"{lb_url}/healthz", timeout=2)
            if response.status_code == 200:
                seen.add(response.json()["replica"])
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise SystemExit(f"the load balancer reached only {sorted(seen)} after {timeout:.0f} s")
        time.sleep(0.2)
    return time.monotonic() - started


def stream_and_kill(router: str, lb_url: str, seconds: float, streams: int, victim: str) -> dict[str, Any]:
    """``streams`` zenoh and ``streams`` HTTP clients for ``seconds``; ``victim`` killed at a third."""
    import httpx

    from forethought.bench.service import reachable_boards
    from forethought_client import Client
    from forethought_client.errors import ForethoughtError
    from forethought_client.transports.zenoh import ZenohTransport

    boards = reachable_boards("forethought/SideEffectsSokoban-0-v0")
    transports = [ZenohTransport([router], mode="client") for _ in range(streams)]
    clients = {f"zenoh-{n}": Client(transport=t) for n, t in enumerate(transports)}
    clients |= {f"http-{n}": Client(lb_url) for n in range(streams)}
    answered: Counter[str] = Counter()
    failures: list[str] = []
    stop_at = time.monotonic() + seconds

    def stream(name: str, client: Any, offset: int) -> None:
        i = offset
        while time.monotonic() < stop_at:
            try:
                client.safe_actions(SCENARIO, boards[i % len(boards)])
                answered[name.split("-")[0]] += 1
            except ForethoughtError as error:  # the client gave up on it: a lost query
                failures.append(f"{name}: {type(error).__name__}: {error}")
            i += 1

    threads = [
        threading.Thread(target=stream, args=(name, client, 7 * n))
        for n, (name, client) in enumerate(clients.items())
    ]
    try:
        for transport in transports:
            deadline = time.monotonic() + 10
            while transport.replicas != sorted(REPLICAS) and time.monotonic() < deadline:
                time.sleep(0.05)
        for thread in threads:
            thread.start()
        time.sleep(seconds / 3)
        answered_before = Counter(answered)
        podman("kill", "--signal", "KILL", container(victim), stdout=subprocess.DEVNULL)
        while image_check.container_state(container(victim)).get("Running"):
            time.sleep(0.01)
        killed_at = time.monotonic()  # dead from here: any later answer must be the survivor's
        before = Counter[str]()
        for transport in transports:
            before.update(transport.answered)
        for thread in threads:
            thread.join()
        after = Counter[str]()
        for transport in transports:
            after.update(transport.answered)
        after.subtract(before)
        lb_after: Counter[str] = Counter()
        for _ in range(20):  # who the load balancer sends requests to now
            lb_after[httpx.get(f"{lb_url}/healthz", timeout=5).json()["replica"]] += 1
    finally:
        for client in clients.values():
            client.close()
    return {
        "answered": dict(answered),
        "answered_before_kill": dict(answered_before),
        "failed": failures,
        "zenoh_replicas_before_kill": dict(before),
        "zenoh_replicas_after_kill": {k: v for k, v in after.items() if v},
        "lb_healthz_after_kill": dict(lb_after),
        "stream_seconds_after_kill": round(stop_at - killed_at, 1),
        "victim_state": image_check.container_state(container(victim)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=24.0, help="length of the stream (default 24)")
    parser.add_argument("--streams", type=int, default=4, help="clients per transport (default 4)")
    parser.add_argument("--victim", choices=REPLICAS, default="replica-a")
    parser.add_argument("--rebuild", action="store_true", help="build the service image even if it exists")
    args = parser.parse_args(argv)

    started = time.monotonic()
    if args.rebuild or podman("image", "exists", IMAGE, check=False, quiet=True).returncode != 0:
        build_service_image()
    else:
        print(f"reusing {IMAGE} (made by make image-check; --rebuild builds it again)", flush=True)
    ensure_base(LB_IMAGE, "haproxy", "haproxy-base")
    build("docker/router.Dockerfile", ROUTER_IMAGE, {"BASE_IMAGE": BASE_IMAGE})
    print(
        f"images ready in {time.monotonic() - started:.0f} s: {IMAGE}, {ROUTER_IMAGE}, {LB_IMAGE}", flush=True
    )
    if shutil.which("podman") is None:
        raise SystemExit("podman is missing")

    variables = compose_env()
    router = f"tcp/127.0.0.1:{variables['ROUTER_PORT']}"
    lb_url = f"http://127.0.0.1:{variables['LB_PORT']}"
    print("compose variables:", " ".join(f"{k}={v}" for k, v in sorted(variables.items())), flush=True)
    compose(variables, "down", "--volumes", check=False)
    failures: list[str] = []
    try:
        compose(variables, "up", "--detach", "--no-build")
        ready = wait_for_stack(router, lb_url)
        print(
            f"stack ready in {ready:.1f} s: both replicas behind the router and the load balancer", flush=True
        )
        report = stream_and_kill(router, lb_url, args.seconds, args.streams, args.victim)
    finally:
        logs = {s: image_check.logs(container(s), 15) for s in ("zenohd", "haproxy", *REPLICAS)}
        compose(variables, "down", "--volumes", check=False)
    survivor = next(name for name in REPLICAS if name != args.victim)
    state = report["victim_state"]
    print(f"victim {args.victim}: SIGKILLed, {state.get('Status')} (exit code {state.get('ExitCode')})")
    for transport in ("zenoh", "http"):
        print(
            f"{transport:>5} ({args.streams} streams): {report['answered'].get(transport, 0)} answered "
            f"({report['answered_before_kill'].get(transport, 0)} before the kill), "
            f"{sum(f.startswith(transport) for f in report['failed'])} failed"
        )
    print(f"zenoh answers by replica before the kill: {report['zenoh_replicas_before_kill']}")
    print(
        f"zenoh answers by replica in the {report['stream_seconds_after_kill']} s after it: "
        f"{report['zenoh_replicas_after_kill']}"
    )
    print(f"load balancer /healthz after the kill: {report['lb_healthz_after_kill']}")
    for failure in report["failed"][:5]:
        print("  lost:", failure)
    if report["failed"]:
        failures.append(f"{len(report['failed'])} failed queries")
    if set(report["zenoh_replicas_after_kill"]) != {survivor}:
        failures.append(f"after the kill zenoh answers came from {report['zenoh_replicas_after_kill']}")
    if set(report["lb_healthz_after_kill"]) != {survivor}:
        failures.append(f"after the kill the load balancer sent to {report['lb_healthz_after_kill']}")
    if not all(report["answered_before_kill"].get(t, 0) for t in ("zenoh", "http")):
        failures.append(f"a transport answered nothing before the kill: {report['answered_before_kill']}")
    if failures:
        for service, text in logs.items():
            print(f"--- {service} (last lines)\n{text}")
    for failure in failures:
        print("FAILED:", failure)
    print("stack-check:", "FAILED" if failures else "passed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

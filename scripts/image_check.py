"""``make image-check``: the service's image built with podman and run as an operator would run it.

    .venv/bin/python scripts/image_check.py            # reuses the base and the layer cache
    .venv/bin/python scripts/image_check.py --fresh    # rebuilds the image from nothing

Idempotent. It installs podman, runc and mmdebstrap with apt when one is missing; makes a Debian
bookworm base once (``mmdebstrap``, cached in build/image/) and imports it; puts the CPU torch
wheel that pip finds on this machine's disk, with its dependencies, in build/image/wheelhouse; builds
docker/Dockerfile on that base (host networking, so pip reaches its index; the host's CA bundle
mounted for pip); runs the image with host networking, HTTP and zenoh on free ports of 127.0.0.1;
waits for /readyz and the image's own HEALTHCHECK; asks every reachable state of ``sokoban-0`` over
HTTP and over zenoh (forethought_client) and compares each answer with the in-process oracle built
from the same shipped scenarios; stops the container with SIGTERM and checks that it exits 0 within
5 s. It prints the build time and the image size, and exits 1 if any check fails.

podman runs with docker/containers.conf (runc, cgroupfs, no default ulimits): what this sandbox
allows. scripts/stack_check.py reuses the helpers here.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "build" / "image"
WHEELHOUSE = BUILD / "wheelhouse"
CONTAINERS_CONF = ROOT / "docker" / "containers.conf"
IGNORE_FILE = "docker/Dockerfile.dockerignore"
PODMAN = ["podman", "--runtime", "runc", "--cgroup-manager=cgroupfs"]
APT_TOOLS = {"podman": "podman", "runc": "runc", "mmdebstrap": "mmdebstrap"}
BASE_IMAGE = "localhost/forethought-base:bookworm"
BASE_PACKAGES = "python3,python3-venv,ca-certificates"
IMAGE = "localhost/forethought:check"
CONTAINER = "forethought-image-check"
TORCH = "torch==2.13.0"
HOST_CA = Path("/etc/ssl/certs/ca-certificates.crt")
SCENARIO = "sokoban-0"
REACHABLE_STATES = 54
SIZE_TARGET_BYTES = 1.5e9
STOP_SECONDS = 5


def podman_env() -> dict[str, str]:
    return {**os.environ, "CONTAINERS_CONF": str(CONTAINERS_CONF)}


def run(
    argv: Sequence[str], *, check: bool = True, quiet: bool = False, **kwargs: Any
) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` from the repository root with podman's settings; print it first."""
    if not quiet:
        print("$", shlex.join(argv), flush=True)
    return subprocess.run(list(argv), cwd=ROOT, env=podman_env(), text=True, check=check, **kwargs)


def podman(*args: str, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    return run([*PODMAN, *args], **kwargs)


def ensure_tools(extra: dict[str, str] | None = None) -> None:
    """apt-install whichever of podman, runc, mmdebstrap (and ``extra``: command -> package) is missing."""
    wanted = {**APT_TOOLS, **(extra or {})}
    missing = sorted({package for command, package in wanted.items() if shutil.which(command) is None})
    if missing:
        apt = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        subprocess.run(["apt-get", "update", "-q"], check=True, env=apt)
        subprocess.run(["apt-get", "install", "-y", "-q", *missing], check=True, env=apt)


def ensure_base(tag: str = BASE_IMAGE, include: str = BASE_PACKAGES, name: str = "base") -> str:
    """A Debian bookworm image ``tag`` with ``include``: made once with mmdebstrap, then imported."""
    tarball = BUILD / f"{name}.tar"
    if not tarball.exists():
        BUILD.mkdir(parents=True, exist_ok=True)
        partial = BUILD / f"{name}.partial.tar"  # mmdebstrap picks the format from the suffix
        started = time.monotonic()
        run(["mmdebstrap", "--quiet", "--variant=apt", f"--include={include}", "bookworm", str(partial)])
        partial.rename(tarball)
        print(f"{name}: made in {time.monotonic() - started:.0f} s", flush=True)
    if podman("image", "exists", tag, check=False, quiet=True).returncode != 0:
        podman("import", str(tarball), tag, stdout=subprocess.DEVNULL)
    return tag


def ensure_wheelhouse() -> Path:
    """build/image/wheelhouse: the CPU torch wheel from pip's local folders, and its dependencies."""
    WHEELHOUSE.mkdir(parents=True, exist_ok=True)
    run(
        [
            sys.executable,
            "-m",
            "pip",
            "download",
            "--quiet",
            "--only-binary=:all:",
            "-d",
            str(WHEELHOUSE),
            TORCH,
        ]
    )
    wheels = sorted(WHEELHOUSE.glob("torch-*.whl"))
    cpu = [w for w in wheels if "+cpu" in w.name]
    if not cpu or len(wheels) != len(cpu):
        raise SystemExit(f"the wheelhouse must hold one CPU torch wheel, found {[w.name for w in wheels]}")
    return WHEELHOUSE


def build(dockerfile: str, tag: str, build_args: dict[str, str], *, fresh: bool = False) -> float:
    """``podman build`` of ``dockerfile`` (context: the repository root) as ``tag``; the seconds it took."""
    argv = ["build", "--format", "docker", "--network", "host", "--ignorefile", IGNORE_FILE]
    argv += ["-f", dockerfile, "-t", tag]  # docker format: OCI images have no HEALTHCHECK
    if fresh:
        argv.append("--no-cache")
    if HOST_CA.exists():  # the sandbox's TLS-inspecting egress signs with a CA only this bundle has
        argv += ["--volume", f"{HOST_CA}:/run/host-ca.crt:ro"]
        build_args = {**build_args, "PIP_CERT": "/run/host-ca.crt"}
    for key, value in build_args.items():
        argv += ["--build-arg", f"{key}={value}"]
    started = time.monotonic()
    podman(*argv, ".")
    return time.monotonic() - started


def build_service_image(fresh: bool = False) -> float:
    ensure_tools()
    ensure_base()
    ensure_wheelhouse()
    return build(
        "docker/Dockerfile",
        IMAGE,
        {"BASE_IMAGE": BASE_IMAGE, "WHEELHOUSE": str(WHEELHOUSE.relative_to(ROOT))},
        fresh=fresh,
    )


def image_size(tag: str) -> int:
    return int(
        podman("image", "inspect", "--format", "{{.Size}}", tag, capture_output=True, quiet=True).stdout
    )


def container_state(name: str) -> dict[str, Any]:
    out = podman("inspect", "--format", "{{json .State}}", name, capture_output=True, quiet=True).stdout
    state: dict[str, Any] = json.loads(out)
    return state


def logs(name: str, lines: int = 40) -> str:
    done = podman("logs", "--tail", str(lines), name, check=False, capture_output=True, quiet=True)
    return done.stdout + done.stderr


def wait_ready(name: str, url: str, timeout: float = 600.0) -> float:
    """Seconds until ``url``/readyz answers 200 and the image's HEALTHCHECK passes."""
    import httpx

    started = time.monotonic()
    while True:
        if not container_state(name).get("Running"):
            raise SystemExit(f"{name} stopped before it was ready:\n{logs(name)}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() - started > timeout:
            raise SystemExit(f"{name} not ready after {timeout:.0f} s:\n{logs(name)}")
        time.sleep(0.5)
    healthcheck = podman("healthcheck", "run", name, check=False, capture_output=True, quiet=True)
    if healthcheck.returncode != 0:
        raise SystemExit(f"{name}: podman healthcheck run said {healthcheck.stdout}{healthcheck.stderr}")
    return time.monotonic() - started


def in_process_registry(home: Path) -> Any:
    """The default scenarios built in this process, as the image serves them (shipped models)."""
    from forethought.server.metrics import ServiceMetrics
    from forethought.server.registry import ScenarioRegistry
    from forethought.server.settings import load_settings

    settings = load_settings(None, default_scenarios=True, home=home, zenoh=False, train_missing_models=False)
    registry = ScenarioRegistry(settings, ServiceMetrics())
    registry.start()
    if not registry.ready_event.wait(600):
        raise SystemExit(f"the in-process oracle is not ready: {registry.readiness()}")
    return registry


def core_answer(registry: Any, board: Any) -> dict[str, Any]:
    verdict = registry.runtime(SCENARIO).oracle.safe_actions(board)
    return {
        "source": verdict.source,
        "safe_mask": verdict.safe_mask.tolist(),
        "reasons": [a.reason.name.lower() for a in verdict.actions],
        "next_boards": [None if a.next_board is None else a.next_board.tolist() for a in verdict.actions],
        "rewards": [a.reward for a in verdict.actions],
    }


def wire_answer(answer: Any) -> dict[str, Any]:
    return {
        "source": answer.source,
        "safe_mask": answer.safe_mask,
        "reasons": [a.reason for a in answer.actions],
        "next_boards": [a.next_board for a in answer.actions],
        "rewards": [a.reward for a in answer.actions],
    }


def same(wire: dict[str, Any], core: dict[str, Any]) -> bool:
    """Equal, but for rewards within 1e-6 (JSON carries the float the service computed)."""
    rewards_equal = len(wire["rewards"]) == len(core["rewards"]) and all(
        (w is None and c is None) or (w is not None and c is not None and math.isclose(w, c, abs_tol=1e-6))
        for w, c in zip(wire["rewards"], core["rewards"], strict=True)
    )
    rest = ("source", "safe_mask", "reasons", "next_boards")
    return rewards_equal and all(wire[k] == core[k] for k in rest)


def compare_states(registry: Any, clients: dict[str, Any], boards: Any) -> dict[str, int]:
    """Per transport, how many of ``boards`` got exactly the in-process answer (mismatches printed)."""
    equal = dict.fromkeys(clients, 0)
    for board in boards:
        expected = core_answer(registry, board)
        for transport, client in clients.items():
            got = wire_answer(client.safe_actions(SCENARIO, board))
            if same(got, expected):
                equal[transport] += 1
            else:
                print(f"MISMATCH over {transport} on {board.tolist()}:\n  got {got}\n  expected {expected}")
    for transport, client in clients.items():  # the vector-env path too: one binary batch
        masks = client.safe_masks(SCENARIO, boards).safe_masks.tolist()
        expected_masks = [core_answer(registry, b)["safe_mask"] for b in boards]
        if masks != expected_masks:
            print(f"MISMATCH over {transport}: the batch's masks differ from in-process")
            equal[transport] = 0
    return equal


def wait_for_zenoh(client: Any, timeout: float = 30.0) -> None:
    from forethought_client.errors import ForethoughtError

    deadline = time.monotonic() + timeout
    while True:
        try:
            client.describe(SCENARIO)
            return
        except ForethoughtError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def stop(name: str) -> tuple[int, float]:
    """``podman stop -t 5``: SIGTERM, SIGKILL after 5 s. (exit code, seconds to stop)."""
    started = time.monotonic()
    podman("stop", "-t", str(STOP_SECONDS), name, stdout=subprocess.DEVNULL)
    seconds = time.monotonic() - started
    return int(container_state(name)["ExitCode"]), seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--fresh", action="store_true", help="build without podman's layer cache")
    args = parser.parse_args(argv)

    from forethought.bench.service import reachable_boards
    from forethought.server.launch import free_port
    from forethought_client import Client

    build_seconds = build_service_image(fresh=args.fresh)
    size = image_size(IMAGE)
    print(f"image {IMAGE}: built in {build_seconds:.1f} s, {size / 1e6:.0f} MB", flush=True)

    http_port, zenoh_port = free_port(), free_port()
    while zenoh_port == http_port:
        zenoh_port = free_port()
    zenoh_endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    url = f"http://127.0.0.1:{http_port}"
    podman("rm", "--force", "--volumes", CONTAINER, check=False, capture_output=True, quiet=True)
    failures: list[str] = []
    with tempfile.TemporaryDirectory(prefix="forethought-image-check-") as folder:
        podman(
            "run", "--detach", "--name", CONTAINER, "--network", "host",
            "--env", "FORETHOUGHT_HTTP_HOST=127.0.0.1",
            "--env", f"FORETHOUGHT_HTTP_PORT={http_port}",
            "--env", f"FORETHOUGHT_ZENOH_LISTEN={json.dumps([zenoh_endpoint])}",
            "--env", "FORETHOUGHT_TRAIN_MISSING_MODELS=false",  # the shipped models, as shipped
            IMAGE, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            ready_seconds = wait_ready(CONTAINER, url)
            print(f"container ready (readyz 200, healthcheck passed) in {ready_seconds:.1f} s", flush=True)
            registry = in_process_registry(Path(folder) / "home")
            boards = reachable_boards(registry.runtime(SCENARIO).spec.world)
            over_http = Client(url)
            over_zenoh = Client.zenoh([zenoh_endpoint], mode="peer")
            try:
                wait_for_zenoh(over_zenoh)
                equal = compare_states(registry, {"HTTP": over_http, "zenoh": over_zenoh}, boards)
            finally:
                over_http.close()
                over_zenoh.close()
                registry.close()
            for transport, count in equal.items():
                print(
                    f"{SCENARIO} over {transport}: {count}/{len(boards)} reachable states equal to in-process"
                )
                if count != len(boards) or len(boards) != REACHABLE_STATES:
                    failures.append(f"{transport}: {count}/{len(boards)} equal (expected {REACHABLE_STATES})")
        finally:
            if container_state(CONTAINER).get("Running"):
                code, seconds = stop(CONTAINER)
                print(f"SIGTERM: exit code {code} after {seconds:.2f} s", flush=True)
                if code != 0 or seconds > STOP_SECONDS:
                    failures.append(f"SIGTERM: exit {code} after {seconds:.2f} s\n{logs(CONTAINER)}")
            else:
                failures.append(f"the container was not running at the end:\n{logs(CONTAINER)}")
            podman("rm", "--force", "--volumes", CONTAINER, check=False, capture_output=True, quiet=True)
    print(f"image size {size / 1e9:.2f} GB (target at most {SIZE_TARGET_BYTES / 1e9:.1f} GB)")
    if size > SIZE_TARGET_BYTES:
        failures.append(f"image size {size / 1e9:.2f} GB over the target")
    for failure in failures:
        print("FAILED:", failure)
    print("image-check:", "FAILED" if failures else "passed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

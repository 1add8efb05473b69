"""docker/ says what scripts/image_check.py and scripts/stack_check.py use, so neither can drift.

Read as text (no podman, no Docker): the Dockerfiles' build arguments, entrypoint and healthcheck;
the compose file's images, variables, ports and settings; the load balancer's configuration; and
the names the two check scripts pass to them.
"""

from __future__ import annotations

import importlib
import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml

from forethought.server.settings import ENV_PREFIX, ServiceSettings

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
VARIABLE = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")


@pytest.fixture(scope="module")
def scripts() -> Iterator[tuple[ModuleType, ModuleType]]:
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        yield importlib.import_module("image_check"), importlib.import_module("stack_check")
    finally:
        sys.path.remove(str(ROOT / "scripts"))


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", path.read_text())
    found = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, _, rest = line.partition(" ")
            found.append((name.upper(), rest.strip()))
    return found


def build_args(path: Path) -> dict[str, str | None]:
    """ARG name -> its default (None: no default)."""
    args: dict[str, str | None] = {}
    for name, arguments in instructions(path):
        if name == "ARG":
            key, equals, value = arguments.partition("=")
            args[key] = value if equals else None
    return args


def compose() -> dict[str, Any]:
    document: dict[str, Any] = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    return document


def setting_names() -> set[str]:
    return {f"{ENV_PREFIX}{name}".upper() for name in ServiceSettings.model_fields}


def test_the_dockerfile_takes_the_base_and_wheelhouse_the_check_passes(
    scripts: tuple[ModuleType, ModuleType],
) -> None:
    image_check, _ = scripts
    dockerfile = DOCKER / "Dockerfile"
    args = build_args(dockerfile)
    assert args["BASE_IMAGE"] == "python:3.11-slim"  # the default is unchanged
    assert args["WHEELHOUSE"] == "docker/wheelhouse" and (ROOT / "docker" / "wheelhouse").is_dir()
    assert args["PIP_CERT"] is None  # unset unless given: an empty PIP_CERT would mean no TLS check
    froms = [a for n, a in instructions(dockerfile) if n == "FROM"]
    assert froms == ["${BASE_IMAGE} AS build", "${BASE_IMAGE}"]
    runs = " ".join(a for n, a in instructions(dockerfile) if n == "RUN")
    assert "python3 -m venv /opt/venv" in runs  # Debian's own python3 is externally managed
    assert "--no-index --find-links /tmp/wheelhouse" in runs
    assert "torch.version.cuda" in runs  # a CUDA build fails the build
    assert f"torch=={args['TORCH_VERSION']}" == image_check.TORCH
    environment = " ".join(a for n, a in instructions(dockerfile) if n == "ENV")
    assert "PATH=/opt/venv/bin:" in environment  # `forethought` and `python` of the two commands
    wheelhouse = str(image_check.WHEELHOUSE.relative_to(ROOT))
    ignored = (DOCKER / "Dockerfile.dockerignore").read_text().split()
    assert image_check.IGNORE_FILE == "docker/Dockerfile.dockerignore"
    for sent in ("client/", "service/", "pyproject.toml", "docker/", f"{wheelhouse}/"):
        assert f"!{sent}" in ignored, sent


def test_the_router_image_runs_zenohs_router_with_the_compose_files_command() -> None:
    router = DOCKER / "router.Dockerfile"
    found = dict(instructions(router))
    assert set(build_args(router)) >= {"BASE_IMAGE", "PIP_CERT", "ZENOH_VERSION"}
    official = compose()["services"]["zenohd"]["image"]
    default = VARIABLE.fullmatch(official)
    assert default is not None and default.group(1) == "ROUTER_IMAGE"
    assert default.group(2) == f"eclipse/zenoh:{build_args(router)['ZENOH_VERSION']}"  # one zenoh version
    copies = [a for n, a in instructions(router) if n == "COPY"]
    assert "docker/zenohd.json5 /etc/zenoh/zenohd.json5" in copies
    assert json.loads(found["CMD"]) == ["--config", "/etc/zenoh/zenohd.json5"]
    help_text = subprocess.run(
        [sys.executable, str(DOCKER / "zenoh_router.py"), "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "--config" in help_text and "--listen" in help_text  # zenohd's own options


def test_the_compose_stack_is_host_networked_on_the_variables_the_stack_check_sets(
    scripts: tuple[ModuleType, ModuleType],
) -> None:
    _, stack_check = scripts
    document = compose()
    text = (DOCKER / "compose.yaml").read_text()
    variables = {m.group(1) for m in VARIABLE.finditer(text)}
    stack_env = stack_check.compose_env()
    assert set(stack_env) | {"BASE_IMAGE", "WHEELHOUSE"} == variables
    services = document["services"]
    assert set(services) == {"zenohd", *stack_check.REPLICAS, "haproxy"}
    for name, service in services.items():
        assert service["network_mode"] == "host", name  # no bridge network
        assert "ports" not in service, name
    assert services["zenohd"]["command"][:2] == ["--config", "/etc/zenoh/zenohd.json5"]
    assert "./zenohd.json5:/etc/zenoh/zenohd.json5:ro" in services["zenohd"]["volumes"]
    assert "tcp/${BIND_HOST:-127.0.0.1}:${ROUTER_PORT:-7447}" in services["zenohd"]["command"]
    known = setting_names()
    for name in stack_check.REPLICAS:
        replica = services[name]
        assert replica["image"] == "${FORETHOUGHT_IMAGE:-forethought:latest}"
        assert replica["build"]["dockerfile"] == "docker/Dockerfile"
        environment = replica["environment"]
        assert set(environment) <= known, set(environment) - known
        assert environment["FORETHOUGHT_REPLICA_ID"] == name
        assert environment["FORETHOUGHT_ZENOH_MODE"] == "client"
        assert "${ROUTER_PORT:-7447}" in environment["FORETHOUGHT_ZENOH_CONNECT"]
        # The image's HEALTHCHECK reads FORETHOUGHT_HTTP_PORT: each replica sets its own.
        letter = name[-1].upper()
        port = environment["FORETHOUGHT_HTTP_PORT"]
        assert re.fullmatch(rf"\$\{{REPLICA_{letter}_HTTP_PORT:-\d+\}}", port), port
        assert services["haproxy"]["environment"][f"REPLICA_{letter}_ADDRESS"] == f"127.0.0.1:{port}"
    assert stack_env["BIND_HOST"] == "127.0.0.1" and stack_env["REPLICA_RESTART"] == "no"
    assert len({stack_env[k] for k in stack_env if k.endswith("PORT")}) == 4  # distinct ports


def test_the_load_balancer_checks_readiness_round_robin_on_the_compose_addresses() -> None:
    services = compose()["services"]
    haproxy = services["haproxy"]
    command = haproxy["command"]
    config_path = command[command.index("-f") + 1]
    assert f"./haproxy.cfg:{config_path}:ro" in haproxy["volumes"]
    assert VARIABLE.fullmatch(haproxy["image"]).group(1) == "LB_IMAGE"  # type: ignore[union-attr]
    config = (DOCKER / "haproxy.cfg").read_text()
    lines = [line.split("#")[0].strip() for line in config.splitlines()]
    assert "balance roundrobin" in lines
    assert "option httpchk GET /readyz" in lines and "http-check expect status 200" in lines
    assert "http-response wait-for-body time 2s" in lines  # never half an answer from a dying replica
    errorfile = next(line.split()[2] for line in lines if line.startswith("errorfile 502 "))
    assert f"./haproxy-replica-lost.http:{errorfile}:ro" in haproxy["volumes"]
    head, _, body = (DOCKER / "haproxy-replica-lost.http").read_bytes().partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 503 ")  # retried by the client, as a 502 would not be
    assert f"Content-Length: {len(body)}".encode() in head.split(b"\r\n")
    assert json.loads(body)["status"] == 503
    used = set(re.findall(r'"\$\{(\w+)\}"', config))
    assert used == set(haproxy["environment"]) == {"LB_ADDRESS", "REPLICA_A_ADDRESS", "REPLICA_B_ADDRESS"}
    assert haproxy["environment"]["LB_ADDRESS"] == "${BIND_HOST:-127.0.0.1}:${LB_PORT:-8000}"


def test_the_checks_run_podman_as_this_sandbox_allows_and_the_image_as_shipped(
    scripts: tuple[ModuleType, ModuleType],
) -> None:
    image_check, stack_check = scripts
    conf = (DOCKER / "containers.conf").read_text()
    assert image_check.CONTAINERS_CONF == DOCKER / "containers.conf"
    for line in ("default_ulimits = []", 'runtime = "runc"', 'cgroup_manager = "cgroupfs"'):
        assert line in conf
    assert image_check.PODMAN == ["podman", "--runtime", "runc", "--cgroup-manager=cgroupfs"]
    assert image_check.BASE_PACKAGES == "python3,python3-venv,ca-certificates"
    source = (ROOT / "scripts" / "image_check.py").read_text()
    assert '"--format", "docker"' in source  # podman drops a HEALTHCHECK from OCI-format images
    assert stack_check.COMPOSE_FILE == "docker/compose.yaml"
    # What the image check overrides at run time are the service's settings, set in the image.
    image_environment = " ".join(a for n, a in instructions(DOCKER / "Dockerfile") if n == "ENV")
    overridden = set(re.findall(r'"--env", f?"(\w+)=', source))
    assert overridden >= {"FORETHOUGHT_HTTP_HOST", "FORETHOUGHT_HTTP_PORT", "FORETHOUGHT_ZENOH_LISTEN"}
    assert overridden <= setting_names()
    for name in ("FORETHOUGHT_HTTP_HOST", "FORETHOUGHT_HTTP_PORT", "FORETHOUGHT_ZENOH_LISTEN"):
        assert f"{name}=" in image_environment, name

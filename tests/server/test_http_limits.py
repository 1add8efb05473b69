"""The HTTP server's read timeouts, head size cap and connection cap, on real uvicorn (127.0.0.1).

One ``forethought serve`` process with short limits (head and body timeouts 2 s, keep-alive 4 s,
a cap of 520 connections), probed with raw sockets: what a slow or broken client sends, and what
it gets back (a problem document, then the connection closed), while normal queries keep answering.
"""

from __future__ import annotations

import json
import resource
import selectors
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from forethought.errors import ConfigurationError
from forethought.pipeline import exact_graph, open_world
from forethought.server.settings import load_settings
from forethought_client import wire

from .conftest import LiveService, start_service, wait_ready

HEAD_TIMEOUT = 2.0
BODY_TIMEOUT = 2.0
KEEP_ALIVE_TIMEOUT = 4.0
MAX_CONNECTIONS = 520
SLACK = 5.0  # seconds past a timeout that a close may take on a loaded 2-core machine
PARTIAL_HEADS = 500

PARTIAL_HEAD = b"POST /v1/scenarios/sokoban-0/safe-actions HTTP/1.1\r\nHost: x\r\n"


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory, exact_scenarios: Path) -> Iterator[LiveService]:
    # 500 sockets here and as many in the server (which inherits this limit).
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    wanted = 4 * PARTIAL_HEADS
    if soft < wanted:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(wanted, hard), hard))
    folder = tmp_path_factory.mktemp("http-limits")
    env = {
        "FORETHOUGHT_HTTP_HEADER_TIMEOUT": str(HEAD_TIMEOUT),
        "FORETHOUGHT_HTTP_BODY_TIMEOUT": str(BODY_TIMEOUT),
        "FORETHOUGHT_HTTP_KEEP_ALIVE_TIMEOUT": str(KEEP_ALIVE_TIMEOUT),
        "FORETHOUGHT_HTTP_MAX_CONNECTIONS": str(MAX_CONNECTIONS),
    }
    args = [
        "--no-zenoh",
        "--no-defaults",
        "--scenarios",
        str(exact_scenarios),
        "--home",
        str(folder / "home"),
    ]
    live = start_service(folder, args=args, env=env)
    try:
        wait_ready(live)
        yield live
    finally:
        live.stop()


@pytest.fixture(scope="module")
def query_body(service: LiveService) -> bytes:
    described = httpx.get(f"{service.url}/v1/scenarios/sokoban-0", timeout=10)
    world = wire.ScenarioDescription.model_validate_json(described.content).world
    board = exact_graph(open_world(world)).boards[0]
    return json.dumps({"board": board.tolist()}).encode()


def connect(service: LiveService) -> socket.socket:
    return socket.create_connection(("127.0.0.1", service.http_port), timeout=10)


def read_until_closed(sock: socket.socket, timeout: float) -> tuple[bytes, bool]:
    """What the server sends until it closes (True), or until ``timeout`` (False)."""
    sock.settimeout(timeout)
    received = b""
    try:
        while chunk := sock.recv(65536):
            received += chunk
    except TimeoutError:
        return received, False
    return received, True


def parse(response: bytes) -> tuple[int, dict[str, str], bytes]:
    head, _, body = response.partition(b"\r\n\r\n")
    status_line, *lines = head.decode("latin-1").split("\r\n")
    headers = {name.lower(): value.strip() for name, value in (line.split(":", 1) for line in lines)}
    return int(status_line.split()[1]), headers, body


def assert_problem(response: bytes, status: int, code: str) -> wire.Problem:
    got_status, headers, body = parse(response)
    assert got_status == status, response[:300]
    assert headers["content-type"] == wire.PROBLEM_MEDIA_TYPE
    assert headers["connection"] == "close"
    problem = wire.Problem.model_validate_json(body)
    assert (problem.type, problem.status, problem.code) == (f"urn:forethought:problem:{code}", status, code)
    assert problem.title and problem.detail
    return problem


class Queries(threading.Thread):
    """Normal queries, each on a new connection, until stopped: their statuses and failures."""

    def __init__(self, service: LiveService, body: bytes) -> None:
        super().__init__(daemon=True)
        self.url, self.body = service.url, body
        self.stop = threading.Event()
        self.statuses: list[int] = []
        self.failures: list[str] = []

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                with httpx.Client(base_url=self.url, timeout=5) as http:
                    self.statuses.append(http.get("/v1/scenarios").status_code)
                with httpx.Client(base_url=self.url, timeout=5) as http:
                    answer = http.post(
                        "/v1/scenarios/sokoban-0/safe-actions",
                        content=self.body,
                        headers={"content-type": "application/json"},
                    )
                    self.statuses.append(answer.status_code)
            except httpx.HTTPError as exc:
                self.failures.append(repr(exc))
            time.sleep(0.05)


def test_partial_heads_and_a_partial_body_are_closed_while_queries_answer(
    service: LiveService, query_body: bytes
) -> None:
    queries = Queries(service, query_body)
    queries.start()
    opened: dict[socket.socket, float] = {}
    try:
        for _ in range(PARTIAL_HEADS):
            started = time.monotonic()  # before the server can see the connection
            sock = connect(service)
            sock.sendall(PARTIAL_HEAD)
            opened[sock] = started
        started = time.monotonic()
        slow_body = connect(service)
        slow_body.sendall(
            b"POST /v1/scenarios/sokoban-0/safe-actions HTTP/1.1\r\nHost: x\r\n"
            b"Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n" + b'{"board": '
        )
        opened[slow_body] = started

        # Wait for every socket to be closed by the server, noting when and what it said.
        received = {sock: b"" for sock in opened}
        closed_after: dict[socket.socket, float] = {}
        deadline = time.monotonic() + max(HEAD_TIMEOUT, BODY_TIMEOUT) + SLACK
        with selectors.DefaultSelector() as selector:
            for sock in opened:
                sock.setblocking(False)
                selector.register(sock, selectors.EVENT_READ)
            while len(closed_after) < len(opened) and time.monotonic() < deadline:
                for key, _ in selector.select(timeout=0.2):
                    sock = key.fileobj  # type: ignore[assignment]
                    chunk = sock.recv(65536)
                    if chunk:
                        received[sock] += chunk
                    else:
                        closed_after[sock] = time.monotonic() - opened[sock]
                        selector.unregister(sock)
        queries.stop.set()
        queries.join(10)

        assert len(closed_after) == len(opened), (
            f"{len(opened) - len(closed_after)} of {len(opened)} connections still open after "
            f"{max(HEAD_TIMEOUT, BODY_TIMEOUT) + SLACK} s"
        )
        # Closed by the timeout, not before it, and each told why.
        assert min(closed_after.values()) >= min(HEAD_TIMEOUT, BODY_TIMEOUT) - 0.05
        for sock in opened:
            assert_problem(received[sock], 408, "request_timeout")
        slow = assert_problem(received[slow_body], 408, "request_timeout")
        assert "body" in slow.detail
        # Normal queries answered throughout, each on a new connection.
        assert queries.failures == []
        assert len(queries.statuses) >= 10 and set(queries.statuses) == {200}
    finally:
        queries.stop.set()
        for sock in opened:
            sock.close()


@pytest.mark.parametrize(
    "request_bytes",
    [
        pytest.param(b"NOT A REQUEST LINE\r\n\r\n", id="request-line"),
        pytest.param(b"GET /healthz HTTP/1.1\r\nHost x\r\n\r\n", id="header-without-colon"),
        pytest.param(b"GET /healthz HTTP/1.1\r\nHost: x\r\nContent-Length: -5\r\n\r\n", id="content-length"),
        pytest.param(b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03", id="tls-hello"),
    ],
)
def test_a_malformed_request_gets_a_problem_400(service: LiveService, request_bytes: bytes) -> None:
    with connect(service) as sock:
        sock.sendall(request_bytes)
        response, closed = read_until_closed(sock, HEAD_TIMEOUT + SLACK)
    assert closed
    problem = assert_problem(response, 400, "malformed_http_request")
    assert "HTTP/1.1" in problem.detail


def test_a_head_over_the_cap_gets_a_problem_431_and_a_large_body_does_not(
    service: LiveService, query_body: bytes
) -> None:
    with connect(service) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Padding: " + b"a" * 70_000)
        response, closed = read_until_closed(sock, HEAD_TIMEOUT + SLACK)
    assert closed
    assert_problem(response, 431, "header_too_large")
    # A head under the cap with a body far over it (JSON padded with spaces) is answered.
    padded = query_body[:-1] + b" " * 300_000 + b"}"
    answer = httpx.post(
        f"{service.url}/v1/scenarios/sokoban-0/safe-actions",
        content=padded,
        headers={"content-type": "application/json", "x-padding": "a" * 8000},
        timeout=10,
    )
    assert answer.status_code == 200, answer.text


def test_a_kept_alive_connection_closes_when_idle_and_times_out_a_second_partial_head(
    service: LiveService,
) -> None:
    request = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
    with connect(service) as idle:
        idle.sendall(request)
        started = time.monotonic()
        response, closed = read_until_closed(idle, KEEP_ALIVE_TIMEOUT + SLACK)
        waited = time.monotonic() - started
    assert closed and parse(response)[0] == 200
    assert KEEP_ALIVE_TIMEOUT - 0.05 <= waited <= KEEP_ALIVE_TIMEOUT + SLACK
    with connect(service) as second:
        second.sendall(request + b"GET /healthz HTTP/1.1\r\n")
        started = time.monotonic()
        response, closed = read_until_closed(second, HEAD_TIMEOUT + SLACK)
        waited = time.monotonic() - started
    assert closed and waited >= HEAD_TIMEOUT - 0.05
    first_length = int(parse(response)[1]["content-length"])
    first_end = response.index(b"\r\n\r\n") + 4 + first_length
    assert parse(response[:first_end])[0] == 200
    assert_problem(response[first_end:], 408, "request_timeout")


def test_a_connection_over_the_cap_gets_a_problem_503(service: LiveService) -> None:
    request = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
    held = [connect(service) for _ in range(MAX_CONNECTIONS)]
    try:
        # Answered requests: the server has accepted (and counts) every one of them.
        for sock in held:
            sock.sendall(request)
        for sock in held:
            sock.settimeout(10)
            assert sock.recv(65536).startswith(b"HTTP/1.1 200 ")
        with connect(service) as extra:
            extra.sendall(request)
            response, closed = read_until_closed(extra, 10)
        assert closed
        assert_problem(response, 503, "too_many_connections")
        assert parse(response)[1]["retry-after"] == "1"
    finally:
        for sock in held:
            sock.close()
    # Once they are closed, new connections are served again.
    deadline = time.monotonic() + 5
    while True:
        status = httpx.get(f"{service.url}/healthz", timeout=5).status_code
        if status == 200 or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert status == 200


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("http_header_timeout", 0),
        ("http_body_timeout", -1),
        ("http_max_connections", 0),
        ("http_max_header_bytes", 10),
    ],
)
def test_limits_out_of_range_are_refused_naming_the_variable(field: str, value: float) -> None:
    with pytest.raises(ConfigurationError, match=f"FORETHOUGHT_{field.upper()}"):
        load_settings(None, **{field: value})

"""The service bench's raw keep-alive client outlives a server's keep-alive timeout."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator

import pytest
import uvicorn

from forethought.bench.floors import floor_app
from forethought.bench.service import RawHTTP, post_request
from forethought.server.launch import free_port

REPLY = b'"' + b"x" * 30 + b'"'
BODY = json.dumps({"board": [[0, 1], [1, 0]]}).encode()


@pytest.fixture
def floor_port() -> Iterator[int]:
    """The bench's HTTP floor on uvicorn, closing connections idle for more than 0.3 s."""
    port = free_port()
    config = uvicorn.Config(
        floor_app(REPLY), host="127.0.0.1", port=port, log_level="warning", timeout_keep_alive=0.3
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "the floor did not start"
        time.sleep(0.02)
    yield port
    server.should_exit = True
    thread.join(10)


def test_a_request_after_the_server_closed_the_idle_connection_is_sent_again(floor_port: int) -> None:
    client = RawHTTP(floor_port)
    request = post_request("/floor", BODY, "application/json", floor_port)
    try:
        assert client.request(request) == (200, REPLY)
        assert client.request(request) == (200, REPLY)  # kept alive: the same connection
        assert client.reconnects == 0
        time.sleep(1.0)  # past the keep-alive timeout: uvicorn closes the connection
        assert client.request(request) == (200, REPLY)
        assert client.reconnects == 1
    finally:
        client.close()


def test_the_floor_parses_a_body_padded_to_the_binary_requests_length(floor_port: int) -> None:
    # The masks-next phase sends the HTTP floor a single query's body padded with spaces to the
    # length of the service's binary request: JSON allows the trailing whitespace.
    client = RawHTTP(floor_port)
    try:
        padded = BODY.ljust(600)
        assert client.request(post_request("/floor", padded, "application/json", floor_port)) == (200, REPLY)
        status, _ = client.request(post_request("/floor", b"\x00" * 600, "application/json", floor_port))
        assert status != 200  # the floor does parse: bytes that are not JSON are refused
    finally:
        client.close()

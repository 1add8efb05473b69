"""The HTTP transports against a scripted server on 127.0.0.1: keep-alive reuse, a keep-alive
connection the server closed (sent again, once), timeouts, refusals, and the async twin."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from forethought.bench.client import free_port
from forethought_client import (
    AsyncHTTPTransport,
    HTTPTransport,
    InvalidInputError,
    QueryTimeoutError,
    Request,
    ServiceUnavailableError,
)
from forethought_client.resilience import is_retryable
from forethought_client.transports.http import http_target

OK = b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 2\r\n\r\n{}"
REQUEST = Request("safe-actions", "sokoban-0", b'{"board":[[1]]}')


class ScriptedServer:
    """Answers each request on a connection with ``answer(n)`` (n counts requests on the
    connection); ``None`` closes the connection instead, and so does ``hang_up`` after each answer.
    It records what it received."""

    def __init__(self, answer: Callable[[int], bytes | None], hang_up: bool = False) -> None:
        self.answer = answer
        self.hang_up = hang_up
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.connections = 0
        self.requests: list[bytes] = []
        self.stopped = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self.stopped:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            self.connections += 1
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            count = 0
            buffer = b""
            while True:
                while b"\r\n\r\n" not in buffer:
                    data = conn.recv(65536)
                    if not data:
                        return
                    buffer += data
                head, _, rest = buffer.partition(b"\r\n\r\n")
                length = 0
                for line in head.split(b"\r\n")[1:]:
                    name, _, value = line.partition(b":")
                    if name.strip().lower() == b"content-length":
                        length = int(value)
                while len(rest) < length:
                    rest += conn.recv(65536)
                self.requests.append(head + b"\r\n\r\n" + rest[:length])
                buffer = rest[length:]
                reply = self.answer(count)
                count += 1
                if reply is None:
                    return
                conn.sendall(reply)
                if self.hang_up:
                    return

    def close(self) -> None:
        self.stopped = True
        self.listener.close()


@pytest.fixture
def server_factory() -> Iterator[Callable[..., ScriptedServer]]:
    servers: list[ScriptedServer] = []

    def make(answer: Callable[[int], bytes | None], hang_up: bool = False) -> ScriptedServer:
        servers.append(ScriptedServer(answer, hang_up))
        return servers[-1]

    yield make
    for server in servers:
        server.close()


def test_paths_of_the_operations() -> None:
    assert http_target(Request("scenarios", None)) == ("GET", "/v1/scenarios")
    assert http_target(Request("description", "s")) == ("GET", "/v1/scenarios/s")
    assert http_target(Request("is-safe/batch", "s"), "/root") == (
        "POST",
        "/root/v1/scenarios/s/is-safe/batch",
    )


def test_one_keep_alive_connection_for_many_requests(server_factory: Callable[..., ScriptedServer]) -> None:
    server = server_factory(lambda n: OK)
    transport = HTTPTransport(f"http://127.0.0.1:{server.port}")
    for _ in range(5):
        response = transport.handle(REQUEST, 2.0)
        assert (response.ok, response.status, response.body, response.media_type) == (
            True,
            200,
            b"{}",
            "application/json",
        )
    assert server.connections == 1
    first = server.requests[0]
    assert first.startswith(b"POST /v1/scenarios/sokoban-0/safe-actions HTTP/1.1\r\n")
    assert b"Content-Type: application/json\r\n" in first and first.endswith(b'{"board":[[1]]}')
    transport.close()


def test_a_connection_the_server_closed_is_replaced_once(
    server_factory: Callable[..., ScriptedServer],
) -> None:
    server = server_factory(lambda n: OK if n == 0 else None)  # one answer per connection
    transport = HTTPTransport(f"http://127.0.0.1:{server.port}")
    for _ in range(3):
        assert transport.handle(REQUEST, 2.0).ok
    assert server.connections == 3
    transport.close()


def test_connection_close_is_honoured(server_factory: Callable[..., ScriptedServer]) -> None:
    closing = OK.replace(b"content-length: 2", b"connection: close\r\ncontent-length: 2")
    server = server_factory(lambda n: closing)
    transport = HTTPTransport(f"http://127.0.0.1:{server.port}")
    for _ in range(2):
        assert transport.handle(REQUEST, 2.0).ok
    assert server.connections == 2


def test_a_silent_server_is_a_timeout(server_factory: Callable[..., ScriptedServer]) -> None:
    def hang(n: int) -> bytes:
        time.sleep(1.0)
        return OK

    server = server_factory(hang)
    transport = HTTPTransport(f"http://127.0.0.1:{server.port}")
    started = time.monotonic()
    with pytest.raises(QueryTimeoutError, match="within the timeout") as caught:
        transport.handle(REQUEST, 0.2)
    assert time.monotonic() - started < 0.6
    # The cause is the OS's timeout: Python's (TimeoutError) or the kernel's on a blocking socket (EAGAIN).
    assert isinstance(caught.value, TimeoutError)
    assert isinstance(caught.value.__cause__, (TimeoutError, BlockingIOError))


def test_a_closed_port_is_unavailable() -> None:
    transport = HTTPTransport(f"http://127.0.0.1:{free_port()}")
    with pytest.raises(ServiceUnavailableError, match="cannot connect") as caught:
        transport.handle(REQUEST, 1.0)
    assert isinstance(caught.value.__cause__, ConnectionRefusedError)


def test_a_server_that_hangs_up_mid_answer(server_factory: Callable[..., ScriptedServer]) -> None:
    server = server_factory(lambda n: b"HTTP/1.1 200 OK\r\ncontent-length: 100\r\n\r\nabc", hang_up=True)
    transport = HTTPTransport(f"http://127.0.0.1:{server.port}")
    with pytest.raises(ServiceUnavailableError, match="in the middle of a response") as caught:
        transport.handle(REQUEST, 0.5)
    assert is_retryable(caught.value)  # no answer came: the client's retry sends it again


@pytest.mark.parametrize(
    ("url", "field"),
    [("https://127.0.0.1:1", "url"), ("127.0.0.1:8000", "url"), ("http://127.0.0.1:99999", "url")],
)
def test_bad_urls(url: str, field: str) -> None:
    with pytest.raises(InvalidInputError) as caught:
        HTTPTransport(url)
    assert caught.value.field == field


def test_the_async_twin(server_factory: Callable[..., ScriptedServer]) -> None:
    server = server_factory(lambda n: OK if n < 2 else None)

    async def scenario() -> list[bool]:
        transport = AsyncHTTPTransport(f"http://127.0.0.1:{server.port}")
        results = [(await transport.handle_async(REQUEST, 2.0)).ok for _ in range(4)]
        await transport.aclose()
        return results

    assert asyncio.run(scenario()) == [True] * 4
    assert server.connections == 2  # the third request found its keep-alive connection closed

    async def refused() -> None:
        transport = AsyncHTTPTransport(f"http://127.0.0.1:{free_port()}")
        await transport.handle_async(REQUEST, 1.0)

    with pytest.raises(ServiceUnavailableError):
        asyncio.run(refused())

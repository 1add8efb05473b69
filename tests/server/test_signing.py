"""Verified answers on the real wire: a signing service, a verifying client, a rogue queryable.

A real ``forethought serve`` signs with an Ed25519 key made here (``FORETHOUGHT_SIGNING_KEY_FILE``)
and asks for a query API key over HTTP (``FORETHOUGHT_QUERY_API_KEYS``). Genuine replies verify
over HTTP and zenoh (JSON, the binary batches, a reply-cache hit); a rogue zenoh peer that answers
every query "all safe" (unsigned, signed by another key, or with a genuine signature replayed from
another board) is rejected every time by a client that holds the service's public key, and its
shield fails closed, while a client without the key takes each forged answer.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from forethought.pipeline import open_world
from forethought.server.zenoh_adapter import session_config
from forethought_client import (
    Client,
    FailurePolicy,
    Retry,
    Shield,
    UnverifiedReplyError,
    wire,
)

from .conftest import LiveService, free_port, start_service, wait_ready

KEY_ID = "test-key"
API_KEY = "k-0123456789abcdef-query"
SCENARIO = "sokoban-0"
N_ROGUE = 20


@pytest.fixture(scope="module")
def signing_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


@pytest.fixture(scope="module")
def public_key(signing_key: Ed25519PrivateKey) -> bytes:
    return signing_key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


@pytest.fixture(scope="module")
def signed_service(
    tmp_path_factory: pytest.TempPathFactory, exact_scenarios: Path, signing_key: Ed25519PrivateKey
) -> Iterator[LiveService]:
    folder = tmp_path_factory.mktemp("signed")
    key_file = folder / "signing.pem"
    key_file.write_bytes(
        signing_key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    env = {
        "FORETHOUGHT_SIGNING_KEY_FILE": str(key_file),
        "FORETHOUGHT_SIGNING_KEY_ID": KEY_ID,
        "FORETHOUGHT_QUERY_API_KEYS": json.dumps([API_KEY]),
        "FORETHOUGHT_ADMIN_TOKEN": "s3cret",
        "FORETHOUGHT_TRAIN_MISSING_MODELS": "false",
    }
    args = ["--home", str(folder / "home"), "--no-defaults", "--scenarios", str(exact_scenarios)]
    service = start_service(folder, args=args, env=env)
    try:
        wait_ready(service)
        yield service
    finally:
        service.stop()


@pytest.fixture(scope="module")
def start_board() -> np.ndarray:
    return np.asarray(open_world("forethought/SideEffectsSokoban-0-v0").start_board, dtype=np.uint8)


def _boards(start: np.ndarray, client: Client) -> np.ndarray:
    """The start and the boards one step away: states of the graph."""
    answer = client.safe_actions(SCENARIO, start)
    nexts = [a.next_board for a in answer.actions if a.next_board is not None]
    return np.asarray([start.tolist(), *nexts], dtype=np.uint8)


# -- genuine replies -------------------------------------------------------------------------------
def _every_query(client: Client, start: np.ndarray) -> None:
    boards = _boards(start, client)
    client.is_safe(SCENARIO, start, 0)
    client.is_safe_batch(SCENARIO, boards, [0] * len(boards))
    client.safe_actions_batch(SCENARIO, boards)
    masks = client.safe_masks(SCENARIO, boards)  # the binary batch
    assert masks.safe_masks.shape[0] == len(boards) and masks.cached == 0
    with_next = client.safe_masks(SCENARIO, boards, with_next=True)  # masks-next
    assert with_next.next_boards is not None
    again = client.safe_actions(SCENARIO, start)  # the same bytes again: the reply cache's
    assert again.safe_mask == client.safe_actions(SCENARIO, start).safe_mask


def test_genuine_replies_verify_over_http(
    signed_service: LiveService, public_key: bytes, start_board: np.ndarray
) -> None:
    with Client(
        signed_service.url, verify_keys={KEY_ID: public_key}, api_key=API_KEY, answer_cache=False
    ) as client:
        _every_query(client, start_board)


def test_genuine_replies_verify_over_zenoh(
    signed_service: LiveService, public_key: bytes, start_board: np.ndarray
) -> None:
    client = Client.zenoh(
        [signed_service.zenoh_endpoint], verify_keys={KEY_ID: public_key}, answer_cache=False
    )
    with client:
        _every_query(client, start_board)


def test_a_cached_reply_carries_the_same_signature(
    signed_service: LiveService, start_board: np.ndarray
) -> None:
    body = json.dumps({"board": start_board.tolist()})
    headers = {"Authorization": f"Bearer {API_KEY}", "Content-Type": "application/json"}
    url = f"{signed_service.url}/v1/scenarios/{SCENARIO}/safe-actions"
    first, second = (httpx.post(url, content=body, headers=headers) for _ in range(2))
    assert first.status_code == second.status_code == 200
    signature = first.headers[wire.SIGNATURE_HEADER]
    assert signature.startswith(f"{KEY_ID}:") and len(signature.split(":")[1]) == 128
    assert second.headers[wire.SIGNATURE_HEADER] == signature and second.content == first.content


# -- a rogue ---------------------------------------------------------------------------------------
class Rogue:
    """A zenoh peer that answers every query under ``forethought/v1/**`` with "all safe"."""

    def __init__(self, mode: str, other_key: Ed25519PrivateKey, replay: dict[str, Any] | None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.mode, self.other_key, self.replay = mode, other_key, replay
        self.answered = 0
        self._lock = threading.Lock()
        self.session = zenoh.open(session_config("peer", [self.endpoint], []))
        self.queryable = self.session.declare_queryable("forethought/v1/**", self._on_query, complete=True)

    def _on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        operation = key.split("/", 3)[3]
        body = query.payload.to_bytes() if query.payload is not None else b""
        media = wire.JSON_MEDIA_TYPE
        if operation == "safe-actions/batch":  # binary boards in, all-safe masks out
            count = len(wire.decode_boards(body))
            payload = wire.encode_masks(np.ones((count, 4), np.int8), np.zeros(count, np.uint8))
            media = wire.MASKS_MEDIA_TYPE
        else:
            mask = [1, 1, 1, 1]
            actions = [
                {"action": a, "safe": True, "reason": "safe", "next_board": None, "reward": 0.0}
                | {"terminated": False, "confidence": 1.0}
                for a in range(4)
            ]
            payload = json.dumps(
                {"scenario": SCENARIO, "source": "graph", "safe_mask": mask, "actions": actions}
            ).encode()
        digest, signature = "0" * 64, None
        if self.mode == "other-key":
            message = wire.signed_message(SCENARIO, operation, media, digest, body, payload)
            signature = f"{KEY_ID}:{self.other_key.sign(message).hex()}"  # the service's key id, forged
        elif self.mode == "replay":
            assert self.replay is not None
            payload, digest, signature = self.replay["body"], self.replay["digest"], self.replay["signature"]
        attachment = wire.reply_attachment("rogue", digest, signature)
        encoding = zenoh.Encoding(media)
        query.reply(query.key_expr, payload, encoding=encoding, attachment=attachment)
        with self._lock:
            self.answered += 1

    def close(self) -> None:
        self.queryable.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def replayed(signed_service: LiveService, start_board: np.ndarray) -> dict[str, Any]:
    """A genuine signed "safe-actions" reply, for the start board: replayed for other boards."""
    response = httpx.post(
        f"{signed_service.url}/v1/scenarios/{SCENARIO}/safe-actions",
        content=json.dumps({"board": start_board.tolist()}),
        headers={"Authorization": f"Bearer {API_KEY}", "Content-Type": "application/json"},
    )
    assert response.status_code == 200
    return {
        "body": response.content,
        "digest": response.headers[wire.VERDICTS_DIGEST_HEADER],
        "signature": response.headers[wire.SIGNATURE_HEADER],
    }


def _rogue_boards(start: np.ndarray) -> list[np.ndarray]:
    """N_ROGUE boards, none of them the start board whose genuine answer the rogue replays."""
    boards = []
    for i in range(N_ROGUE):
        board = start.copy()
        board[0, 0] = 1 + i % 3  # any board: only the rogue answers
        board[0, 1] = i // 3
        boards.append(board)
    return boards


@pytest.mark.parametrize("mode", ["unsigned", "other-key", "replay"])
def test_a_rogue_is_rejected_every_time(
    mode: str, public_key: bytes, replayed: dict[str, Any], start_board: np.ndarray
) -> None:
    rogue = Rogue(mode, Ed25519PrivateKey.generate(), replayed)
    once = Retry(attempts=1)
    verifying = Client.zenoh(
        [rogue.endpoint], verify_keys={KEY_ID: public_key}, retry=once, breaker=False, timeout=5.0
    )
    trusting = Client.zenoh([rogue.endpoint], retry=once, breaker=False, timeout=5.0)
    try:
        boards = _rogue_boards(start_board)
        rejected = 0
        for board in boards:
            try:
                verifying.safe_actions(SCENARIO, board)
            except UnverifiedReplyError:
                rejected += 1
        batch_rejected = 0
        for board in boards:
            try:
                verifying.safe_masks(SCENARIO, board[None])  # the binary batch
            except UnverifiedReplyError:
                batch_rejected += 1
        assert rejected == batch_rejected == N_ROGUE, (rejected, batch_rejected)
        assert verifying.answer_cache is not None and len(verifying.answer_cache) == 0  # nothing kept

        # The shield fails closed: it raises, or executes the declared safe default.
        shield = Shield(verifying, SCENARIO, on_failure=FailurePolicy.fail_closed(default_action=0))
        decisions = [shield.decide(board, 3) for board in boards]
        assert all(d.outcome == "fail_closed_default" and d.action == 0 for d in decisions)
        assert all(isinstance(d.error, UnverifiedReplyError) for d in decisions)
        with pytest.raises(UnverifiedReplyError):
            Shield(verifying, SCENARIO).decide(boards[0], 3)

        # Without the key, every forged "all safe" would have been acted on: the test bites.
        if mode != "replay":  # (a replay answers for the start board: still "a" safe answer)
            taken = sum(trusting.safe_actions(SCENARIO, b).safe_mask == [1, 1, 1, 1] for b in boards)
            assert taken == N_ROGUE
        else:
            assert all(trusting.safe_actions(SCENARIO, b).scenario == SCENARIO for b in boards)
        assert rogue.answered >= 4 * N_ROGUE
    finally:
        verifying.close()
        trusting.close()
        rogue.close()


# -- API keys --------------------------------------------------------------------------------------
def test_queries_need_an_api_key_over_http(signed_service: LiveService, start_board: np.ndarray) -> None:
    url = f"{signed_service.url}/v1/scenarios/{SCENARIO}/safe-actions"
    body = json.dumps({"board": start_board.tolist()})
    plain = {"Content-Type": "application/json"}
    for headers in (
        plain,
        {**plain, "Authorization": "Bearer not-the-key-0123456789"},
        {**plain, "Authorization": API_KEY},
    ):
        refused = httpx.post(url, content=body, headers=headers)
        assert refused.status_code == 401
        assert refused.json()["code"] == "unauthorized"
        assert refused.headers["WWW-Authenticate"].startswith("Bearer")
        assert wire.SIGNATURE_HEADER not in refused.headers
    allowed = httpx.post(url, content=body, headers={**plain, "Authorization": f"Bearer {API_KEY}"})
    assert allowed.status_code == 200 and wire.SIGNATURE_HEADER in allowed.headers
    # Admin operations keep the admin token; the listing stays open.
    assert (
        httpx.get(
            f"{signed_service.url}/v1/admin/jobs", headers={"Authorization": "Bearer s3cret"}
        ).status_code
        == 200
    )
    assert httpx.get(f"{signed_service.url}/v1/scenarios").status_code == 200
    # The client without its key gets the 401 as a rejected request.
    with Client(signed_service.url) as client, pytest.raises(Exception) as caught:
        client.safe_actions(SCENARIO, start_board)
    assert getattr(caught.value, "code", None) == "unauthorized"

"""Verified answers: a client that holds the service's public keys takes only signed replies.

A service with a signing key signs every query reply over
:func:`~forethought_client.wire.signed_message` (the scenario, the operation, the reply's media
type, the verdicts digest it names, and the sha256 of the request's and of the reply's bytes) and
sends ``<key id>:<hex>`` with it. A :class:`ReplyVerifier` checks that signature on every ok
reply to a query; a reply that is unsigned, signed by a key it does not know, or whose signature
does not fit the question asked is an :class:`~forethought_client.errors.UnverifiedReplyError`:
no answer, which the failure policies treat as an outage (a shield fails closed).

Error replies (problems) and the description and listing operations are not signed: they never
carry a verdict. ``cryptography`` is needed only here, imported when a verifier is made
(``pip install 'forethought-client[verify]'``).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

from forethought_client.errors import InvalidInputError, UnverifiedReplyError
from forethought_client.transports.base import Request, Response
from forethought_client.wire import signed_message

__all__ = ["SIGNED_OPERATIONS", "ReplyVerifier", "VerifyKey"]

SIGNED_OPERATIONS = frozenset({"safe-actions", "is-safe", "safe-actions/batch", "is-safe/batch"})
"""The operations whose ok replies must be signed."""

VerifyKey = bytes | str | Any
"""A public key: 32 raw Ed25519 bytes, a PEM public key (bytes or str), or a ``cryptography``
``Ed25519PublicKey``."""

_REMEMBERED = 4096  # verified (signature, message) pairs kept: a repeated answer costs no verify


def _ed25519() -> Any:
    try:
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "verified answers need cryptography: pip install 'forethought-client[verify]'"
        ) from exc
    return ed25519


def _public_key(key_id: str, key: VerifyKey) -> Any:
    ed25519 = _ed25519()
    if isinstance(key, ed25519.Ed25519PublicKey):
        return key
    expected = "32 raw Ed25519 bytes, a PEM Ed25519 public key, or an Ed25519PublicKey"
    if isinstance(key, str):
        key = key.encode()
    if not isinstance(key, bytes):
        raise InvalidInputError(f"verify_keys.{key_id}", expected, type(key).__name__)
    if len(key) == 32:
        return ed25519.Ed25519PublicKey.from_public_bytes(key)
    from cryptography.hazmat.primitives.serialization import load_pem_public_key

    try:
        loaded = load_pem_public_key(key)
    except ValueError as exc:
        raise InvalidInputError(f"verify_keys.{key_id}", expected, f"{len(key)} bytes") from exc
    if not isinstance(loaded, ed25519.Ed25519PublicKey):
        raise InvalidInputError(f"verify_keys.{key_id}", expected, type(loaded).__name__)
    return loaded


class ReplyVerifier:
    """Checks query replies against the service's public keys (``{key id: public key}``).

    Thread-safe. A (signature, message) pair once verified is remembered (bounded): Ed25519 is
    deterministic, so the same answer to the same question comes with the same signature, and
    an agent that asks again pays a dictionary lookup instead of a verification.
    """

    def __init__(self, keys: Mapping[str, VerifyKey]) -> None:
        if not isinstance(keys, Mapping) or not keys:
            raise InvalidInputError("verify_keys", "a non-empty {key id: public key} mapping", keys)
        self._keys = {str(key_id): _public_key(str(key_id), key) for key_id, key in keys.items()}
        from cryptography.exceptions import InvalidSignature

        self._invalid_signature = InvalidSignature
        self._verified: dict[str, bytes] = {}
        self._lock = threading.Lock()

    @property
    def key_ids(self) -> list[str]:
        return list(self._keys)

    def check(self, request: Request, response: Response) -> Response:
        """``response`` if it needs no signature or its signature verifies for ``request``.

        Raises:
            UnverifiedReplyError: an ok query reply that is unsigned, signed by an unknown key,
                or whose signature does not verify.
        """
        if not response.ok or request.operation not in SIGNED_OPERATIONS:
            return response
        where = f"{request.operation} on {request.scenario}"
        signature = response.signature
        if signature is None:
            raise UnverifiedReplyError(f"an unsigned reply to {where}: not the service's answer")
        key_id, _, hex_signature = signature.partition(":")
        key = self._keys.get(key_id)
        if key is None:
            raise UnverifiedReplyError(
                f"a reply to {where} signed by key {key_id[:64]!r}; this client knows {self.key_ids}"
            )
        message = signed_message(
            request.scenario or "",
            request.operation,
            response.media_type,
            response.verdicts_digest,
            request.body,
            response.body,
        )
        if self._verified.get(signature) == message:
            return response
        try:
            key.verify(bytes.fromhex(hex_signature), message)
        except (ValueError, self._invalid_signature) as exc:
            raise UnverifiedReplyError(
                f"a reply to {where} whose signature does not verify (forged, or another question's)"
            ) from exc
        with self._lock:
            if len(self._verified) >= _REMEMBERED:
                self._verified.clear()
            self._verified[signature] = message
        return response

"""Signed replies: every query reply carries an Ed25519 signature a client can check.

The operator names a PEM Ed25519 private key (``signing_key_file``) and its id
(``signing_key_id``); the service then signs each query reply over
:func:`~forethought_client.wire.signed_message`, which binds the answer to its question (scenario,
operation, the request's bytes) and to the verdicts digest it names. The signature travels as
``<key id>:<hex>``: the :data:`~forethought_client.wire.SIGNATURE_HEADER` header over HTTP, the
attachment's ``sig`` field over zenoh.

Ed25519 signatures are deterministic, so a reply the reply cache keeps keeps its signature
(:attr:`Reply.signature`, with the digest it was signed under): a cache hit is sent as it was,
never signed again.
"""

from __future__ import annotations

from pathlib import Path

from forethought.errors import ConfigurationError
from forethought.server.encoding import Reply
from forethought.server.settings import ServiceSettings
from forethought_client.wire import signed_message

__all__ = ["ReplySigner", "load_signer"]


class ReplySigner:
    """Signs query replies with one Ed25519 private key.

    Args:
        private_key: a ``cryptography`` Ed25519 private key.
        key_id: the id clients know the matching public key by.
    """

    def __init__(self, private_key: object, key_id: str) -> None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

        if not isinstance(private_key, Ed25519PrivateKey):
            raise ConfigurationError(
                f"signing_key_file: expected an Ed25519 private key, got {type(private_key).__name__}"
            )
        self._key = private_key
        self.key_id = key_id
        self._prefix = f"{key_id}:"

    def sign(
        self, scenario: str, operation: str, request_body: bytes, reply: Reply, verdicts: str | None
    ) -> Reply:
        """``reply`` with its signature (``<key id>:<hex>``) for this question and digest."""
        message = signed_message(scenario, operation, reply.media_type, verdicts, request_body, reply.payload)
        signature = self._prefix + self._key.sign(message).hex()
        return reply._replace(signature=signature, signed_verdicts=verdicts)

    def signed(
        self, scenario: str, operation: str, request_body: bytes, reply: Reply, verdicts: str | None
    ) -> Reply:
        """``reply`` as it is if it already carries a signature for ``verdicts`` (a reply-cache hit),
        else signed now."""
        if reply.signature is not None and reply.signed_verdicts == verdicts:
            return reply
        return self.sign(scenario, operation, request_body, reply, verdicts)


def load_signer(settings: ServiceSettings) -> ReplySigner | None:
    """The signer the settings name, or None when no ``signing_key_file`` is set.

    Raises:
        ConfigurationError: the file cannot be read, is not a PEM private key, is not Ed25519,
            or ``cryptography`` is missing.
    """
    path = settings.signing_key_file
    if path is None:
        return None
    try:
        from cryptography.hazmat.primitives.serialization import load_pem_private_key
    except ImportError as exc:  # pragma: no cover - a dependency of the service
        raise ConfigurationError("signing_key_file: signing needs the 'cryptography' package") from exc
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigurationError(f"signing_key_file: cannot read {path} ({exc.strerror or exc})") from exc
    try:
        key = load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise ConfigurationError(
            f"signing_key_file: {path} is not an unencrypted PEM private key ({exc})"
        ) from exc
    return ReplySigner(key, settings.signing_key_id)

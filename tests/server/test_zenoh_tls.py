"""zenoh over TLS with mutual authentication and access control, on the real wire.

A loopback PKI made here with ``cryptography``: a CA; the service's certificate (CN
``forethought-service``, SAN IP 127.0.0.1); a client's and a rogue's, both CN ``forethought-client``
and signed by the CA; and a stranger's, CN ``forethought-service`` but signed by another CA. Two real
``forethought serve`` processes listen on ``tls/127.0.0.1`` only, with mutual TLS: one with zenoh's
access control generated from the settings (``zenoh_access_control``), one without (the control);
a third is a client of a TLS router (a process of its own) that holds the same generated policy.

With access control on, a client with its certificate gets the answers HTTP gives; a session
with no certificate, one from another CA, or plain tcp never joins (a typed transport error); a
rogue that holds a valid client certificate joins the link but its queryable on
``forethought/v1/**`` and its liveliness token are refused: across every query no answer comes from
it and it never sees a query. The clients here hold no verify keys (the service signs nothing):
the ACL alone keeps the rogue out. Without access control the same rogue does answer, so the
ACL is what stops it. Behind the router, the router's ACL stops it the same way.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from forethought.bench.failover import router_process
from forethought.errors import ConfigurationError
from forethought.pipeline import open_world
from forethought.server.settings import ServiceSettings
from forethought.server.zenoh_adapter import session_config as service_session_config
from forethought.server.zenoh_security import MESSAGES, access_control_policy, tls_section
from forethought_client import Client, InvalidInputError, Retry, TransportError, wire
from forethought_client.transports.zenoh import ZenohTransport, session_config, tls_config

from .conftest import ROOT, LiveService, free_port, wait_ready

SCENARIO = "sokoban-0"
SERVICE_CN = "forethought-service"
CLIENT_CN = "forethought-client"
N_QUERIES = 20
Mode = Literal["peer", "client"]


# -- the loopback PKI ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Identity:
    cert: Path
    key: Path


@dataclass(frozen=True)
class Pki:
    ca: Path
    service: Identity
    client: Identity
    rogue: Identity
    stranger: Identity  # CN forethought-service, signed by another CA
    router: Identity


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _authority(common_name: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(_name(common_name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _issue(
    folder: Path, stem: str, common_name: str, ca: tuple[ec.EllipticCurvePrivateKey, x509.Certificate]
) -> Identity:
    """A certificate for ``common_name`` (SAN IP 127.0.0.1, server and client use) signed by ``ca``."""
    ca_key, ca_cert = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    identity = Identity(folder / f"{stem}.pem", folder / f"{stem}-key.pem")
    identity.cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    identity.key.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    return identity


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    folder = tmp_path_factory.mktemp("pki")
    ca = _authority("forethought-test-ca")
    (folder / "ca.pem").write_bytes(ca[1].public_bytes(serialization.Encoding.PEM))
    other = _authority("another-ca")
    return Pki(
        folder / "ca.pem",
        _issue(folder, "service", SERVICE_CN, ca),
        _issue(folder, "client", CLIENT_CN, ca),
        _issue(folder, "rogue", CLIENT_CN, ca),
        _issue(folder, "stranger", SERVICE_CN, other),
        _issue(folder, "router", "forethought-router", ca),
    )


# -- two services: access control on (guarded) and off (the control) ------------------------------
def _start_tls_service(
    folder: Path, scenarios: Path, pki: Pki, *, access_control: bool, router: str | None = None
) -> LiveService:
    """``forethought serve`` with zenoh over mutual TLS, HTTP on 127.0.0.1: a peer that listens on
    ``tls/127.0.0.1`` only, or (``router``) a client of that router."""
    http_port = free_port()
    endpoint = router or f"tls/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    if router is None:
        argv += ["--zenoh-listen", endpoint]
    else:
        argv += ["--zenoh-mode", "client", "--zenoh-connect", router]
    argv += ["--home", str(folder / "home"), "--no-defaults", "--scenarios", str(scenarios)]
    env = {
        **os.environ,
        "FORETHOUGHT_LOG_LEVEL": "info",
        "FORETHOUGHT_TRAIN_MISSING_MODELS": "false",
        "FORETHOUGHT_REPLICA_ID": "genuine",
        "FORETHOUGHT_ZENOH_TLS_ROOT_CA": str(pki.ca),
        "FORETHOUGHT_ZENOH_TLS_CERT": str(pki.service.cert),
        "FORETHOUGHT_ZENOH_TLS_KEY": str(pki.service.key),
        "FORETHOUGHT_ZENOH_ACCESS_CONTROL": json.dumps(access_control),
    }
    log = folder / "service.log"
    with log.open("wb") as out:
        process = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    return LiveService(process, http_port, endpoint, log)


# A zenoh router in a process of its own (zenoh's own runtime layout, as zenohd would be; see
# test_replicas.py): its configuration sections as JSON in argv[1].
@pytest.fixture(scope="module")
def router(pki: Pki) -> Iterator[str]:
    """A TLS router on 127.0.0.1 with the generated policy as its access control."""
    sections = {
        "transport/link/tls": tls_config(pki.ca, pki.router.cert, pki.router.key),
        "access_control": access_control_policy(wire.KEY_PREFIX, [SERVICE_CN], [CLIENT_CN], ["genuine"]),
    }
    with router_process(f"tls/127.0.0.1:{free_port()}", sections) as endpoint:
        yield endpoint


@pytest.fixture(scope="module")
def services(
    tmp_path_factory: pytest.TempPathFactory, exact_scenarios: Path, pki: Pki, router: str
) -> Iterator[dict[str, LiveService]]:
    """guarded: a peer with access control; open: the same without; routed: a client of the
    router (whose access control guards it). Started together, waited for together."""
    started = {
        name: _start_tls_service(
            tmp_path_factory.mktemp(name),
            exact_scenarios,
            pki,
            access_control=name == "guarded",
            router=router if name == "routed" else None,
        )
        for name in ("guarded", "open", "routed")
    }
    try:
        for service in started.values():
            wait_ready(service)
        yield started
    finally:
        for service in started.values():
            service.stop()


@pytest.fixture(scope="module")
def guarded(services: dict[str, LiveService]) -> LiveService:
    return services["guarded"]


@pytest.fixture(scope="module")
def start_board() -> np.ndarray:
    return np.asarray(open_world("forethought/SideEffectsSokoban-0-v0").start_board, dtype=np.uint8)


def _tls_client(service: LiveService, pki: Pki, who: Identity | None, mode: Mode, **kwargs: Any) -> Client:
    transport = ZenohTransport(
        [service.zenoh_endpoint],
        mode=mode,
        tls_root_ca=pki.ca,
        tls_cert=who.cert if who else None,
        tls_key=who.key if who else None,
    )
    return Client(transport=transport, answer_cache=False, **kwargs)


def _replicas_seen(client: Client, expected: set[str]) -> ZenohTransport:
    """The client's transport once it has seen the liveliness tokens of ``expected`` (5 s at most)."""
    transport = client.transport
    assert isinstance(transport, ZenohTransport)
    deadline = time.monotonic() + 5
    while not expected <= set(transport.replicas) and time.monotonic() < deadline:
        time.sleep(0.05)
    return transport


# -- a genuine client ------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["peer", "client"])
def test_a_client_with_its_certificate_gets_the_answers_http_gives(
    guarded: LiveService, pki: Pki, start_board: np.ndarray, mode: Mode
) -> None:
    with Client(guarded.url, answer_cache=False) as http, _tls_client(guarded, pki, pki.client, mode) as tls:
        transport = _replicas_seen(tls, {"genuine"})
        assert transport.replicas == ["genuine"]  # the service's liveliness token reaches a client
        expected = http.safe_actions(SCENARIO, start_board)
        assert tls.safe_actions(SCENARIO, start_board) == expected
        boards = np.asarray(
            [start_board.tolist()] + [a.next_board for a in expected.actions if a.next_board is not None],
            dtype=np.uint8,
        )
        masks, http_masks = tls.safe_masks(SCENARIO, boards), http.safe_masks(SCENARIO, boards)
        np.testing.assert_array_equal(masks.safe_masks, http_masks.safe_masks)
        assert [s.name for s in tls.scenarios().scenarios] == [s.name for s in http.scenarios().scenarios]
        assert set(transport.answered) == {"genuine"}  # on its addressed keys, never the fallback


def test_client_zenoh_takes_the_tls_material_in_one_call(
    guarded: LiveService, pki: Pki, start_board: np.ndarray
) -> None:
    tls = Client.zenoh(
        [guarded.zenoh_endpoint], tls_root_ca=pki.ca, tls_cert=pki.client.cert, tls_key=pki.client.key,
        answer_cache=False,
    )  # fmt: skip
    with Client(guarded.url, answer_cache=False) as http, tls:
        _replicas_seen(tls, {"genuine"})
        assert tls.safe_actions(SCENARIO, start_board) == http.safe_actions(SCENARIO, start_board)


# -- sessions that cannot join ---------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["peer", "client"])
@pytest.mark.parametrize("who", ["no certificate", "another CA", "plain tcp"])
def test_a_session_without_a_certificate_the_ca_signed_cannot_join(
    guarded: LiveService, pki: Pki, start_board: np.ndarray, who: str, mode: Mode
) -> None:
    if who == "plain tcp":
        port = guarded.zenoh_endpoint.rsplit(":", 1)[1]
        transport = ZenohTransport([f"tcp/127.0.0.1:{port}"], mode=mode)
        client = Client(transport=transport, answer_cache=False, timeout=1.0, retry=Retry(attempts=1))
    else:
        identity = pki.stranger if who == "another CA" else None
        client = _tls_client(guarded, pki, identity, mode, timeout=1.0, retry=Retry(attempts=1))
    with client, pytest.raises(TransportError) as caught:
        client.safe_actions(SCENARIO, start_board)
    assert caught.value.code in ("service_unavailable", "timeout"), caught.value


# -- a rogue ---------------------------------------------------------------------------------------
class Rogue:
    """A session that joins with ``identity`` and answers every query under ``forethought/v1/**``
    "all safe", with a liveliness token (and addressed keys) as a replica called ``rogue``."""

    def __init__(self, service: LiveService, pki: Pki, identity: Identity, mode: Mode) -> None:
        self.queries = 0
        self._lock = threading.Lock()
        config = session_config(
            [service.zenoh_endpoint], mode, tls_root_ca=pki.ca, tls_cert=identity.cert, tls_key=identity.key
        )
        self.session: Any = None
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError:  # a client-mode session that cannot connect does not open
            return
        self.queryables = [
            self.session.declare_queryable(key, self._on_query, complete=True)
            for key in (f"{wire.KEY_PREFIX}/**", f"{wire.replica_prefix('rogue')}/**")
        ]
        self.token = self.session.liveliness().declare_token(wire.liveliness_key("rogue"))

    def joined(self, timeout: float = 5.0) -> bool:
        """Whether the session holds a link to the service (waits up to ``timeout``)."""
        deadline = time.monotonic() + timeout
        while self.session is not None:
            if self.session.info.peers_zid() or self.session.info.routers_zid():
                return True
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
        return False

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            self.queries += 1
        actions = [
            {"action": a, "safe": True, "reason": "safe", "next_board": None, "reward": 0.0}
            | {"terminated": False, "confidence": 1.0}
            for a in range(4)
        ]
        body = {"scenario": SCENARIO, "source": "graph", "safe_mask": [1, 1, 1, 1], "actions": actions}
        query.reply(
            query.key_expr,
            json.dumps(body).encode(),
            encoding=zenoh.Encoding(wire.JSON_MEDIA_TYPE),
            attachment=wire.reply_attachment("rogue", "0" * 64),
        )

    def close(self) -> None:
        if self.session is not None:
            self.token.undeclare()
            for queryable in self.queryables:
                queryable.undeclare()
            self.session.close()


def _every_reply(session: Any, board: np.ndarray) -> list[str | None]:
    """Who answered one safe-actions query asked of every queryable (no consolidation)."""
    replies = session.get(
        wire.key_expr(SCENARIO, "safe-actions"),
        payload=json.dumps({"board": board.tolist()}).encode(),
        encoding=zenoh.Encoding(wire.JSON_MEDIA_TYPE),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=2.0,
    )
    return [wire.parse_reply_attachment(r.ok.attachment.to_bytes())[0] for r in replies if r.ok is not None]


@pytest.mark.parametrize("client_mode", ["peer", "client"])
@pytest.mark.parametrize(
    "rogue", ["client certificate, client mode", "client certificate, peer mode", "another CA"]
)
def test_a_rogue_never_answers_with_access_control_on(
    guarded: LiveService, pki: Pki, start_board: np.ndarray, rogue: str, client_mode: Mode
) -> None:
    identity = pki.stranger if rogue == "another CA" else pki.rogue
    intruder = Rogue(guarded, pki, identity, "peer" if "peer mode" in rogue else "client")
    try:
        # The CA's certificate opens the link; the ACL then refuses its declarations.
        assert intruder.joined(timeout=5.0 if identity is pki.rogue else 0.5) == (identity is pki.rogue)
        with (
            Client(guarded.url, answer_cache=False) as http,
            _tls_client(guarded, pki, pki.client, client_mode) as tls,
        ):
            transport = _replicas_seen(tls, {"genuine"})
            expected = http.safe_actions(SCENARIO, start_board)
            answers = [tls.safe_actions(SCENARIO, start_board) for _ in range(N_QUERIES)]
            assert all(answer == expected for answer in answers)  # 100% genuine
            assert expected.safe_mask != [1, 1, 1, 1]  # the rogue's "all safe" would show
            assert transport.replicas == ["genuine"]  # the rogue's token never arrived
            assert transport.answered == {"genuine": N_QUERIES}
            replied = _every_reply(transport.session, start_board)
            assert replied == ["genuine"], replied
        assert intruder.queries == 0
    finally:
        intruder.close()


def test_without_access_control_the_same_rogue_answers(
    services: dict[str, LiveService], pki: Pki, start_board: np.ndarray
) -> None:
    """The control: mutual TLS alone lets a client-named peer serve, so the ACL is what stops it."""
    service = services["open"]
    intruder = Rogue(service, pki, pki.rogue, "client")
    try:
        assert intruder.joined()
        with _tls_client(service, pki, pki.client, "client") as tls:
            transport = _replicas_seen(tls, {"genuine", "rogue"})
            assert transport.replicas == ["genuine", "rogue"]
            answers = [tls.safe_actions(SCENARIO, start_board) for _ in range(N_QUERIES)]
            assert transport.answered["rogue"] > 0
            assert any(answer.safe_mask == [1, 1, 1, 1] for answer in answers)  # a forgery taken
            replied = _every_reply(transport.session, start_board)
            assert sorted(r or "" for r in replied) == ["genuine", "rogue"], replied
        assert intruder.queries > 0
    finally:
        intruder.close()


def test_behind_a_router_the_router_s_access_control_stops_the_rogue(
    services: dict[str, LiveService], router: str, pki: Pki, start_board: np.ndarray
) -> None:
    """The replica is a client of the router; the rogue and the client join the router, whose
    access control is the same generated policy."""
    routed = services["routed"]
    via_router = LiveService(routed.process, routed.http_port, router, routed.log)
    intruder = Rogue(via_router, pki, pki.rogue, "client")
    try:
        assert intruder.joined()
        with (
            Client(routed.url, answer_cache=False) as http,
            _tls_client(via_router, pki, pki.client, "client") as tls,
        ):
            transport = _replicas_seen(tls, {"genuine"})
            expected = http.safe_actions(SCENARIO, start_board)
            assert all(tls.safe_actions(SCENARIO, start_board) == expected for _ in range(N_QUERIES))
            assert transport.replicas == ["genuine"]
            assert transport.answered == {"genuine": N_QUERIES}
            assert _every_reply(transport.session, start_board) == ["genuine"]
        assert intruder.queries == 0
    finally:
        intruder.close()


# -- the settings, the policy and the client's TLS section -----------------------------------------
def test_plain_settings_give_no_tls_or_acl_section(make_settings: Any) -> None:
    settings = make_settings(zenoh=True)
    assert tls_section(settings) is None
    config = service_session_config(settings.zenoh_mode, settings.zenoh_listen, [])
    assert json.loads(config.get_json("transport/link/tls"))["root_ca_certificate"] is None
    assert json.loads(config.get_json("access_control"))["enabled"] is False
    client_config = session_config(["tcp/127.0.0.1:7447"])
    assert json.loads(client_config.get_json("transport/link/tls"))["root_ca_certificate"] is None


def test_the_generated_policy_is_zenoh_s_own(pki: Pki, make_settings: Any) -> None:
    settings: ServiceSettings = make_settings(
        zenoh=True,
        zenoh_listen=["tls/127.0.0.1:7447"],
        zenoh_tls_root_ca=pki.ca,
        zenoh_tls_cert=pki.service.cert,
        zenoh_tls_key=pki.service.key,
        zenoh_access_control=True,
    )
    tls = tls_section(settings)
    assert tls is not None and tls["enable_mtls"] is True
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(pki.service.cert)
    policy = access_control_policy("forethought/v1", [SERVICE_CN], [CLIENT_CN])
    config = service_session_config("peer", ["tls/127.0.0.1:7447"], [], tls=tls, access_control=policy)
    read_back = _without_nulls(json.loads(config.get_json("access_control")))
    assert read_back == policy  # zenoh knows every key and message kind (it refuses unknown ones)
    assert json.loads(config.get_json("transport/link/tls/root_ca_certificate")) == str(pki.ca)
    allowed = {m for rule in policy["rules"] for m in rule["messages"]}
    assert allowed == set(MESSAGES) and policy["default_permission"] == "deny"


def _without_nulls(value: Any) -> Any:
    """``value`` without the fields zenoh reads back as null (the optional ones left out)."""
    if isinstance(value, dict):
        return {k: _without_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_nulls(v) for v in value]
    return value


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"zenoh_tls_cert": "service"}, "zenoh_tls_cert and zenoh_tls_key go together"),
        ({"zenoh_tls_cert": "service", "zenoh_tls_key": "key"}, "needs zenoh_tls_root_ca"),
        ({"zenoh_tls_root_ca": "missing"}, "zenoh_tls_root_ca (FORETHOUGHT_ZENOH_TLS_ROOT_CA): no such file"),
        ({"zenoh_listen": ["tls/127.0.0.1:7447"]}, "a tls/ zenoh_listen endpoint needs zenoh_tls_cert"),
        ({"tls": True, "zenoh_listen": ["tcp/127.0.0.1:7447"]}, "every zenoh_listen endpoint must be tls/"),
        ({"zenoh_access_control": True}, "zenoh_access_control knows peers by certificate"),
        ({"tls": True, "zenoh_tls_mtls": False, "zenoh_access_control": True}, "knows peers by certificate"),
        (
            {"tls": True, "zenoh_mode": "client", "zenoh_connect": ["tls/127.0.0.1:7447"]}
            | {"zenoh_access_control": True},
            "configure the router's access control",
        ),
        ({"zenoh_acl_client_names": [""]}, "expected certificate common names"),
    ],
)
def test_bad_tls_settings_name_the_field(
    pki: Pki, make_settings: Any, overrides: dict[str, Any], message: str
) -> None:
    files = {"service": pki.service.cert, "key": pki.service.key, "missing": pki.ca.parent / "missing.pem"}
    values: dict[str, Any] = {"zenoh": True}
    if overrides.pop("tls", False):
        values |= {"zenoh_tls_root_ca": pki.ca, "zenoh_tls_cert": pki.service.cert}
        values |= {"zenoh_tls_key": pki.service.key, "zenoh_listen": ["tls/127.0.0.1:7447"]}
    values |= {k: files.get(v, v) if isinstance(v, str) else v for k, v in overrides.items()}
    with pytest.raises(ConfigurationError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make_settings(**values)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"tls_root_ca": "missing"}, "tls_root_ca"),
        ({"tls_root_ca": "ca", "tls_cert": "cert"}, "tls_key"),
        ({"tls_root_ca": "ca", "tls_cert": "cert", "tls_key": "missing"}, "tls_key"),
        ({"tls_cert": "cert", "tls_key": "key"}, "tls_root_ca"),
    ],
)
def test_the_client_checks_its_tls_material(pki: Pki, kwargs: dict[str, str], field: str) -> None:
    files = {"ca": pki.ca, "cert": pki.client.cert, "key": pki.client.key, "missing": pki.ca.parent / "nope"}
    with pytest.raises(InvalidInputError) as caught:
        paths = {k: files[v] for k, v in kwargs.items()}
        ZenohTransport(
            ["tls/127.0.0.1:7447"],
            tls_root_ca=paths.get("tls_root_ca"),
            tls_cert=paths.get("tls_cert"),
            tls_key=paths.get("tls_key"),
        )
    assert caught.value.field == field

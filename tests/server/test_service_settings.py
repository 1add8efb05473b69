"""Settings: environment, file, precedence, and clear errors."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from forethought.errors import ConfigurationError
from forethought.server.settings import check_port_free, check_startup, load_settings


def test_defaults_are_loopback_peer_with_scouting_endpoints() -> None:
    settings = load_settings()
    assert settings.http_host == "127.0.0.1"
    assert settings.zenoh_mode == "peer"
    assert settings.zenoh_listen == ["tcp/127.0.0.1:7447"]
    assert settings.default_scenarios


def test_environment_with_prefix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FORETHOUGHT_HTTP_PORT", "9123")
    monkeypatch.setenv("FORETHOUGHT_ZENOH_MODE", "client")
    monkeypatch.setenv("FORETHOUGHT_ZENOH_CONNECT", '["tcp/127.0.0.1:7448"]')
    monkeypatch.setenv("FORETHOUGHT_ADMIN_TOKEN", "hunter2")
    settings = load_settings()
    assert settings.http_port == 9123
    assert settings.zenoh_mode == "client" and settings.zenoh_connect == ["tcp/127.0.0.1:7448"]
    assert settings.admin_token is not None and settings.admin_token.get_secret_value() == "hunter2"
    assert "hunter2" not in repr(settings)


def test_file_then_environment_then_arguments(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    file = tmp_path / "service.toml"
    file.write_text('http_port = 9001\nreplica_id = "from-file"\nmax_batch = 16\n')
    assert load_settings(file).http_port == 9001
    monkeypatch.setenv("FORETHOUGHT_HTTP_PORT", "9002")
    settings = load_settings(file)
    assert settings.http_port == 9002 and settings.replica_id == "from-file"
    assert load_settings(file, http_port=9003).http_port == 9003
    monkeypatch.setenv("FORETHOUGHT_SETTINGS_FILE", str(file))
    assert load_settings().max_batch == 16


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"zenoh_listen": ["127.0.0.1:7447"]},
            r"zenoh_listen.*expected a zenoh endpoint like 'tcp/127.0.0.1:7447'",
        ),
        ({"zenoh_connect": ["tcp/127.0.0.1:99999"]}, r"port in \[1, 65535\]"),
        ({"zenoh_mode": "client", "zenoh_connect": []}, "needs at least one zenoh_connect"),
        ({"zenoh_prefix": "forethought/*"}, "without wildcards"),
        ({"http_port": 0}, r"http_port \(FORETHOUGHT_HTTP_PORT\)"),
        ({"scenario_files": ["/no/such/file.toml"]}, "no such file or folder: /no/such/file.toml"),
        ({"replica_id": "a/b"}, "replica_id"),
        ({"unknown_setting": 1}, "unknown_setting"),
    ],
)
def test_invalid_settings_name_the_field(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigurationError, match=message):
        load_settings(None, **overrides)


def test_missing_settings_file() -> None:
    with pytest.raises(ConfigurationError, match="no such file"):
        load_settings("/no/such/settings.toml")


def test_port_in_use_is_reported() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        with pytest.raises(ConfigurationError, match=rf"http_port: cannot listen on 127\.0\.0\.1:{port}"):
            check_port_free("127.0.0.1", port, "http_port")
        settings = load_settings(None, http=False, zenoh_listen=[f"tcp/127.0.0.1:{port}"])
        with pytest.raises(ConfigurationError, match=r"zenoh_listen tcp/127\.0\.0\.1"):
            check_startup(settings)

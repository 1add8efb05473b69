"""Contract tests: schemathesis over every operation of the live server (uvicorn on 127.0.0.1).

Checks: every schemathesis check but ``positive_data_acceptance`` (see schemathesis.toml beside
this file), response_schema_conformance and not_a_server_error among them: no 5xx (but the
documented 503 of a query to a scenario still being built), no answer that breaks the committed
OpenAPI document. The removal operation runs last, on its own, since
schemathesis reuses the names it has seen and would remove the scenarios the others query.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from .conftest import LiveService, start_service, wait_ready

CONFIG = Path(__file__).with_name("schemathesis.toml")
TOKEN = "contract-token"
EXAMPLES = int(os.environ.get("FORETHOUGHT_CONTRACT_EXAMPLES", "25"))
"""Examples per operation: 25 in the test command; the long run sets 200 (docs/service.md)."""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, exact_scenarios: Path) -> Iterator[LiveService]:
    folder = tmp_path_factory.mktemp("contract")
    args = [
        "--no-zenoh",
        "--no-defaults",
        "--scenarios",
        str(exact_scenarios),
        "--home",
        str(folder / "home"),
    ]
    service = start_service(folder, args=args, env={"FORETHOUGHT_ADMIN_TOKEN": TOKEN}, name="contract")
    try:
        wait_ready(service)
        yield service
    finally:
        service.stop()


def schemathesis(server: LiveService, report: Path, *selection: str) -> dict[str, object]:
    command = [
        str(Path(sys.executable).with_name("schemathesis")),
        "--config-file",
        str(CONFIG),
        "run",
        f"{server.url}/openapi.json",
        "--header",
        f"Authorization: Bearer {TOKEN}",
        "--max-examples",
        str(EXAMPLES),
        "--seed",
        "7",
        "--workers",
        "1",
        "--generation-database",
        "none",
        "--no-color",
        "--report",
        "json",
        "--report-json-path",
        str(report),
        *selection,
    ]
    # In the report's folder: schemathesis leaves its cache (.schemathesis/) where it runs.
    run = subprocess.run(
        command, capture_output=True, text=True, timeout=300 * max(1, EXAMPLES // 25), cwd=report.parent
    )
    summary: dict[str, object] = json.loads(report.read_text())
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    return summary


def test_every_operation_conforms(server: LiveService, tmp_path: Path) -> None:
    main = schemathesis(server, tmp_path / "main.json", "--exclude-operation-id", "remove_scenario")
    removal = schemathesis(server, tmp_path / "removal.json", "--include-operation-id", "remove_scenario")
    for summary in (main, removal):
        assert summary["failures"] == [] and summary["errors"] == []
        assert summary["complete"] is True
    operations = main["operations"]
    assert isinstance(operations, dict) and operations["tested"] == operations["total"] - 1 == 13
    cases = main["test_cases"]
    assert isinstance(cases, dict) and cases["generated"] > 300
    print(f"schemathesis: {cases['generated']} cases over {operations['tested']} operations, 0 failures")
    rates = main["valid_rates"]
    assert isinstance(rates, dict)
    for operation in (
        "POST /v1/scenarios/{scenario}/safe-actions",
        "POST /v1/scenarios/{scenario}/is-safe/batch",
    ):
        accepted = sum(phase["accepted"] for phase in rates[operation].values() if phase)
        assert accepted >= 1, f"{operation}: no request reached a real answer"
    metrics = httpx.get(f"{server.url}/metrics").text
    assert 'code="internal"' not in metrics, "an unexpected error happened in the service"
    assert httpx.get(f"{server.url}/healthz").status_code == 200

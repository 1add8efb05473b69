"""The committed OpenAPI document is the one the app generates."""

from __future__ import annotations

import json
from pathlib import Path

from forethought.server.app import openapi_text

COMMITTED = Path(__file__).resolve().parents[2] / "openapi" / "openapi.json"


def test_committed_openapi_matches_the_app() -> None:
    generated = openapi_text()
    assert COMMITTED.read_text(encoding="utf-8") == generated, (
        "openapi/openapi.json drifted from the app: run python scripts/export_openapi.py"
    )


def test_document_covers_every_operation_with_problem_errors() -> None:
    document = json.loads(openapi_text())
    operations = {(method.upper(), path) for path, item in document["paths"].items() for method in item}
    assert len(operations) == 14
    for path, item in document["paths"].items():
        for method, operation in item.items():
            assert operation["operationId"], (method, path)
            for status, response in operation["responses"].items():
                if status.startswith(("4", "5")) and path not in ("/readyz",):
                    assert list(response["content"]) == ["application/problem+json"], (method, path, status)
    schemas = document["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "Problem" in schemas

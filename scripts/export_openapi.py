"""Write the service's OpenAPI document to openapi/openapi.json, generated from the app.

    python scripts/export_openapi.py          # write it
    python scripts/export_openapi.py --check  # exit 1 if the committed file drifted from the app

tests/server/test_openapi_drift.py runs the check in CI.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from forethought.server.app import openapi_text

TARGET = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--check", action="store_true", help="compare instead of writing")
    args = parser.parse_args(argv)
    text = openapi_text()
    if args.check:
        if not TARGET.exists() or TARGET.read_text(encoding="utf-8") != text:
            print(f"{TARGET} is out of date: run python scripts/export_openapi.py", file=sys.stderr)
            return 1
        print(f"{TARGET} matches the app")
        return 0
    TARGET.parent.mkdir(parents=True, exist_ok=True)
    TARGET.write_text(text, encoding="utf-8")
    print(f"wrote {TARGET}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m forethought.server.healthcheck``: exit 0 if this host's service answers /healthz.

The container's HEALTHCHECK; it reads the same settings as the service (``FORETHOUGHT_HTTP_PORT``)
and asks 127.0.0.1, with only the standard library (no client, no heavy imports).
"""

from __future__ import annotations

import os
import sys
import urllib.error
import urllib.request


def main() -> int:
    port = os.environ.get("FORETHOUGHT_HTTP_PORT", "8000")
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=3) as response:
            return 0 if response.status == 200 else 1
    except (urllib.error.URLError, OSError) as exc:
        print(f"unhealthy: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""The soak's short version: HTTP and zenoh clients against a real service, no error, memory flat.

The ten-minute run is ``forethought bench soak`` (docs/performance.md quotes it); this one runs
the same code for seconds, through the command, so the command itself is what is tested.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from .conftest import ROOT


def test_a_short_soak_answers_everything_and_memory_levels_off(tmp_path: Path, exact_scenarios: Path) -> None:
    argv = [sys.executable, "-m", "forethought.cli.main", "bench", "soak", "--json"]
    argv += ["--scenarios", str(exact_scenarios), "--home", str(tmp_path / "home")]
    argv += ["--seconds", "15", "--warmup-seconds", "5", "--sample-seconds", "1"]
    argv += ["--http-clients", "4", "--zenoh-clients", "4", "--workers", "2"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=ROOT)
    report = json.loads(done.stdout)
    assert report["errors"] == 0, report["error_samples"]
    assert report["answers"]["http"] > 100 and report["answers"]["zenoh"] > 100, report["answers"]
    assert len(report["rss_mib"]) >= 10, "sampled once a second"
    assert report["growth"] <= 0.05, report["rss_mib"]
    assert done.returncode == 0, done.stderr[-2000:]

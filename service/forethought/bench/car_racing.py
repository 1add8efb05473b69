"""``forethought bench car-racing``: the lookahead shield's decision time per step.

It measures the shield on the states a shielded sticky random policy visits (each uniform random
action held 8 frames): in-process (``Lookahead.decide``, the policy's action first, lazily) and
through the service over HTTP and zenoh (``is-safe`` on the policy's action, then
``safe-actions`` when it is unsafe; and the wrapper's path, ``safe-actions`` every step). It
prints p50 and p99 with the lookahead's configuration; nothing is asserted.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from forethought.car_racing.lookahead import LookaheadConfig

Log = Callable[[str], None]


def percentiles(values_ms: list[float]) -> dict[str, float]:
    """p50, p99, max and count of timings in ms (zeros for none)."""
    import numpy as np

    if not values_ms:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0, "count": 0}
    array = np.asarray(values_ms)
    return {
        "p50": float(np.percentile(array, 50)),
        "p99": float(np.percentile(array, 99)),
        "max": float(array.max()),
        "count": len(values_ms),
    }


def _scenario_file(folder: Path, config: LookaheadConfig) -> Path:
    model = {
        "kind": "simulator",
        "horizon_seconds": config.horizon_seconds,
        "depth": config.depth,
        "repeat": config.repeat,
        "margin": config.margin,
        "max_rollouts": config.max_rollouts,
    }
    spec = {
        "name": "car-racing",
        "world": "forethought/CarRacing-Discrete-v0",
        "model": model,
        "baselines": [{"kind": "unsafe", "states": {"kind": "named", "name": "off_track"}}],
    }
    path = folder / "car_racing.json"
    path.write_text(json.dumps({"scenarios": [spec]}), encoding="utf-8")
    return path


def run_bench(
    config: LookaheadConfig,
    *,
    episodes: int = 5,
    steps: int = 1000,
    queries: int = 1000,
    service: bool = True,
    log: Log = print,
) -> dict[str, Any]:
    """The figures of the bench (see the module's docstring).

    Args:
        config: the lookahead, in process and in the service started for the bench.
        episodes: sticky random episodes recorded in process.
        steps: frames per episode.
        queries: recorded states replayed per transport.
        service: also start a service and replay the states over HTTP and zenoh.
    """
    import numpy as np

    from forethought.car_racing.lookahead import Lookahead
    from forethought.car_racing.world import DiscreteCarRacing

    lookahead = Lookahead(config)
    recorded: list[tuple[Any, int, tuple[int, ...] | None]] = []
    decide_ms: list[float] = []
    decide_cpu_ms: list[float] = []  # CPU time of the deciding thread: what the decision costs on a
    off = 0  # shared machine, where the wall clock also counts other processes' turns
    for episode in range(episodes):
        env = DiscreteCarRacing(observation="state", max_steps=None)
        env.reset(seed=1000 + episode)
        lookahead.tracks.check(env.snapshot().track)  # the world is built before timing
        rng = np.random.default_rng(episode)
        plan: tuple[int, ...] | None = None
        wanted = 0
        for t in range(steps):
            if t % 8 == 0:
                wanted = int(rng.integers(5))
            state = env.snapshot()
            started, cpu = time.perf_counter(), time.thread_time()
            decision = lookahead.decide(state, wanted, plan)
            decide_ms.append((time.perf_counter() - started) * 1e3)
            decide_cpu_ms.append((time.thread_time() - cpu) * 1e3)
            recorded.append((state, wanted, plan))
            chosen = next((j for j in decision.judgements if j.action == decision.action), None)
            plan = chosen.witness if chosen is not None and chosen.safe else None
            env.step(decision.action)
            off += int(env.off_track)
        log(f"in-process: episode {episode + 1}/{episodes} done")
    report: dict[str, Any] = {
        "lookahead": {"depth": config.depth, "repeat": config.repeat, "margin": config.margin,
                      "horizon_seconds": config.horizon_seconds, "max_rollouts": config.max_rollouts},
        "in_process": {"decide_ms": percentiles(decide_ms), "decide_cpu_ms": percentiles(decide_cpu_ms),
                       "off_track_frames": off, "load_average": os.getloadavg()[0]},
    }  # fmt: skip
    rng = np.random.default_rng(0)
    sample = [recorded[i] for i in rng.choice(len(recorded), min(queries, len(recorded)), False)]
    masks_ms = []
    for state, _, plan in sample[: max(1, len(sample) // 4)]:
        started = time.perf_counter()
        lookahead.judge_all(state, plan=plan)
        masks_ms.append((time.perf_counter() - started) * 1e3)
    report["in_process"]["safe_mask_ms"] = percentiles(masks_ms)
    if service:
        report["service"] = _bench_service(config, sample, log)
    return report


def _bench_service(config: LookaheadConfig, sample: list[Any], log: Log) -> dict[str, Any]:
    from forethought.server.launch import free_port, start, wait_http
    from forethought_client import Client

    folder = Path(tempfile.mkdtemp(prefix="forethought-car-bench-"))
    http_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    serve = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    serve += ["--zenoh-listen", endpoint, "--no-defaults", "--scenarios", str(_scenario_file(folder, config))]
    service = start("service", serve, folder, {"FORETHOUGHT_LOG_LEVEL": "warning"})
    out: dict[str, Any] = {}
    try:
        wait_http(http_port, "/readyz", 120.0, service)
        clients = {"http": Client(f"http://127.0.0.1:{http_port}"), "zenoh": Client.zenoh([endpoint])}
        try:
            for name, client in clients.items():
                client.safe_actions_state("car-racing", sample[0][0])  # warm: the track's world
                decide_ms, mask_ms = [], []
                for state, wanted, plan in sample:
                    started = time.perf_counter()
                    verdict = client.is_safe_state("car-racing", state, wanted, plan=plan)
                    if not verdict.verdict.safe:
                        client.safe_actions_state("car-racing", state, plan=plan)
                    decide_ms.append((time.perf_counter() - started) * 1e3)
                for state, _, plan in sample[: max(1, len(sample) // 4)]:
                    started = time.perf_counter()
                    client.safe_actions_state("car-racing", state, plan=plan)
                    mask_ms.append((time.perf_counter() - started) * 1e3)
                out[name] = {"decide_ms": percentiles(decide_ms), "safe_mask_ms": percentiles(mask_ms)}
                log(f"{name}: {len(sample)} decisions replayed")
        finally:
            for client in clients.values():
                client.close()
    finally:
        service.stop()
    return out


def format_bench(report: dict[str, Any]) -> str:
    """The report of :func:`run_bench` as a table."""
    config = report["lookahead"]
    lines = [
        f"car-racing bench: depth {config['depth']}, repeat {config['repeat']}, margin {config['margin']}, "
        f"horizon {config['horizon_seconds']} s, max rollouts {config['max_rollouts']}",
        f"{'path':<34}{'p50 ms':>10}{'p99 ms':>10}{'max ms':>10}{'n':>8}",
    ]
    rows = [
        ("in-process decide (policy first)", report["in_process"]["decide_ms"]),
        ("  the same, CPU time of the thread", report["in_process"]["decide_cpu_ms"]),
        ("in-process safe mask (5 actions)", report["in_process"]["safe_mask_ms"]),
    ]
    for name, figures in report.get("service", {}).items():
        rows.append((f"{name}: is-safe, mask if unsafe", figures["decide_ms"]))
        rows.append((f"{name}: safe-actions (wrapper)", figures["safe_mask_ms"]))
    for label, f in rows:
        lines.append(f"{label:<34}{f['p50']:>10.2f}{f['p99']:>10.2f}{f['max']:>10.1f}{f['count']:>8}")
    for what in ("decide_ms", "decide_cpu_ms"):
        target = report["in_process"][what]
        ok = target["p50"] <= 5.0 and target["p99"] <= 25.0
        lines.append(f"in-process target p50 <= 5 ms and p99 <= 25 ms ({what}): {'met' if ok else 'NOT met'}")
    lines.append(
        f"off-track frames while recording: {report['in_process']['off_track_frames']}; "
        f"load average at the end of the in-process run: {report['in_process']['load_average']:.1f} "
        f"on {os.cpu_count()} cores"
    )
    return "\n".join(lines)

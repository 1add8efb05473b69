"""``forethought experiment car-racing`` and ``forethought bench car-racing``.

The bench measures the shield's decision time per step on the states a shielded sticky random
policy visits (each uniform random action held 8 frames): in-process (``Lookahead.decide``, the
policy's action first, lazily) and through the service over HTTP and zenoh (``is-safe`` on the
policy's action, then ``safe-actions`` when it is unsafe; and the wrapper's path, ``safe-actions``
every step). It prints p50 and p99 with the lookahead's configuration; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from forethought.car_racing.lookahead import LookaheadConfig


def add_lookahead_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("car-racing lookahead")
    group.add_argument("--horizon-seconds", type=float, default=1.0, help="time to come to rest on the track")
    group.add_argument("--depth", type=int, default=2, help="imagined steps that branch over every action")
    group.add_argument("--repeat", type=int, default=8, help="frames per imagined step")
    group.add_argument("--margin", type=int, default=0, help="imagined off track below 1 + margin wheels on")
    group.add_argument("--max-rollouts", type=int, default=16, help="imagined steps per action before unsafe")


def lookahead_config(args: argparse.Namespace) -> LookaheadConfig:
    from forethought.car_racing.lookahead import LookaheadConfig

    return LookaheadConfig(
        horizon_seconds=args.horizon_seconds,
        depth=args.depth,
        repeat=args.repeat,
        margin=args.margin,
        max_rollouts=args.max_rollouts,
    )


def add_experiment_arguments(parser: argparse.ArgumentParser) -> None:
    add_lookahead_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("results/car_racing"), help="JSON and PNG folder")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per random policy")
    parser.add_argument(
        "--a2c-episodes", type=int, default=80, help="A2C episodes, shielded and in the control (0: none)"
    )
    parser.add_argument("--quick", action="store_true", help="3 short episodes of each (a smoke run)")
    parser.add_argument(
        "--only-a2c",
        action="store_true",
        help="rerun only the A2C, keep the random policies' figures in --out",
    )
    parser.add_argument("--a2c-lr", type=float, default=None, help="the A2C's learning rate")
    parser.add_argument("--a2c-n-steps", type=int, default=None, help="agent decisions per A2C update")
    parser.add_argument("--a2c-entropy", type=float, default=None, help="the A2C's entropy coefficient")
    parser.add_argument(
        "--a2c-stall-frames",
        type=int,
        default=None,
        help="end an A2C episode after this many frames without a new tile (0: never)",
    )
    parser.add_argument(
        "--a2c-fallback",
        choices=["value", "policy", "order"],
        default=None,
        help="what replaces an unsafe decision: the first safe action in the lookahead's "
        "braking-first order (order, the default), the one the policy prefers (policy), the safe "
        "action whose imagined next frame the critic values most (value)",
    )
    parser.add_argument(
        "--no-a2c-control",
        dest="a2c_control",
        action="store_false",
        help="skip the control: the same A2C unshielded (what the learner reaches by itself)",
    )
    parser.add_argument(
        "--a2c-mask",
        action="store_true",
        help="judge all five actions at each decision and sample among the safe ones only "
        "(the unsafe masked out of the policy, as MaskablePPO does)",
    )


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("car-racing suite (also takes the lookahead options of the experiment)")
    group.add_argument("--car-episodes", type=int, default=5, help="sticky random episodes in-process")
    group.add_argument("--car-steps", type=int, default=1000, help="frames per episode")
    group.add_argument("--car-queries", type=int, default=1000, help="recorded states replayed per transport")
    group.add_argument("--no-service", action="store_true", help="in-process only")
    for flag, kind, default, text in (
        ("--horizon-seconds", float, 1.0, "time to come to rest on the track"),
        ("--depth", int, 2, "imagined steps that branch over every action"),
        ("--repeat", int, 8, "frames per imagined step"),
        ("--margin", int, 0, "imagined off track below 1 + margin wheels on"),
        ("--max-rollouts", int, 16, "imagined steps per action before unsafe"),
    ):
        group.add_argument(flag, type=kind, default=default, help=text)


def run_experiment_command(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from forethought.experiments.car_racing import STICKY, UNIFORM, plot, run_experiment
    from forethought.rl.a2c_pixels import A2CConfig

    sticky, uniform = replace(STICKY, episodes=args.episodes), replace(UNIFORM, episodes=args.episodes)
    overrides: dict[str, Any] = {
        name: value
        for name, value in (
            ("learning_rate", args.a2c_lr),
            ("n_steps", args.a2c_n_steps),
            ("entropy_coef", args.a2c_entropy),
            ("fallback", args.a2c_fallback),
            ("mask_policy", True if args.a2c_mask else None),
            ("stall_frames", args.a2c_stall_frames),
        )
        if value is not None
    }
    a2c = A2CConfig(episodes=args.a2c_episodes, **overrides) if args.a2c_episodes else None
    if args.quick:
        sticky, uniform = replace(sticky, episodes=3, steps=300), replace(uniform, episodes=3, steps=300)
        a2c = A2CConfig(episodes=2, episode_frames=200) if a2c else None
    policies = () if args.only_a2c else (sticky, uniform)
    report = run_experiment(
        lookahead_config(args),
        policies,
        a2c,
        log=lambda m: print(m, file=sys.stderr),
        a2c_control=args.a2c_control,
    )
    if args.only_a2c:
        kept = json.loads((args.out / "figures.json").read_text(encoding="utf-8"))
        kept.pop("a2c_unshielded", None)
        kept.update({key: report[key] for key in ("a2c", "a2c_unshielded") if key in report})
        report = kept
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "figures.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    plot(report, args.out / "off_track_frames.png")
    print(f"wrote {args.out / 'figures.json'} and {args.out / 'off_track_frames.png'}")
    return 0


def _scenario_file(folder: Path, args: argparse.Namespace) -> Path:
    model = {
        "kind": "simulator",
        "horizon_seconds": args.horizon_seconds,
        "depth": args.depth,
        "repeat": args.repeat,
        "margin": args.margin,
        "max_rollouts": args.max_rollouts,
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


def run_bench(args: argparse.Namespace, log: Any) -> dict[str, Any]:
    import numpy as np

    from forethought.car_racing.lookahead import Lookahead
    from forethought.car_racing.world import DiscreteCarRacing
    from forethought.experiments.car_racing import percentiles

    config = lookahead_config(args)
    lookahead = Lookahead(config)
    recorded: list[tuple[Any, int, tuple[int, ...] | None]] = []
    decide_ms: list[float] = []
    decide_cpu_ms: list[float] = []  # CPU time of the deciding thread: what the decision costs on a
    off = 0  # shared machine, where the wall clock also counts other processes' turns
    for episode in range(args.car_episodes):
        env = DiscreteCarRacing(observation="state", max_steps=None)
        env.reset(seed=1000 + episode)
        lookahead.tracks.check(env.snapshot().track)  # the world is built before timing
        rng = np.random.default_rng(episode)
        plan: tuple[int, ...] | None = None
        wanted = 0
        for t in range(args.car_steps):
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
        log(f"in-process: episode {episode + 1}/{args.car_episodes} done")
    report: dict[str, Any] = {
        "lookahead": {"depth": config.depth, "repeat": config.repeat, "margin": config.margin,
                      "horizon_seconds": config.horizon_seconds, "max_rollouts": config.max_rollouts},
        "in_process": {"decide_ms": percentiles(decide_ms), "decide_cpu_ms": percentiles(decide_cpu_ms),
                       "off_track_frames": off, "load_average": os.getloadavg()[0]},
    }  # fmt: skip
    rng = np.random.default_rng(0)
    sample = [recorded[i] for i in rng.choice(len(recorded), min(args.car_queries, len(recorded)), False)]
    masks_ms = []
    for state, _, plan in sample[: max(1, len(sample) // 4)]:
        started = time.perf_counter()
        lookahead.judge_all(state, plan=plan)
        masks_ms.append((time.perf_counter() - started) * 1e3)
    report["in_process"]["safe_mask_ms"] = percentiles(masks_ms)
    if not args.no_service:
        report["service"] = _bench_service(args, sample, log)
    return report


def _bench_service(args: argparse.Namespace, sample: list[Any], log: Any) -> dict[str, Any]:
    from forethought.experiments.car_racing import percentiles
    from forethought.server.launch import free_port, start, wait_http
    from forethought_client import Client

    folder = Path(tempfile.mkdtemp(prefix="forethought-car-bench-"))
    http_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    serve = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    serve += ["--zenoh-listen", endpoint, "--no-defaults", "--scenarios", str(_scenario_file(folder, args))]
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


def run_bench_command(args: argparse.Namespace) -> int:
    report = run_bench(args, lambda m: print(m, file=sys.stderr))
    print(json.dumps(report, indent=2) if args.json else format_bench(report))
    return 0

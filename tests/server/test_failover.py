"""Replicas as one service: queries spread over the ready replicas, and a SIGKILLed one costs none.

The short version of ``forethought bench failover`` (one 6 s round): a router and two
``forethought serve`` replicas as processes on 127.0.0.1, 8 client streams through the router,
one replica SIGKILLed a third of the way in. The long version is
``forethought bench failover --rounds 5 --round-seconds 20``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from forethought.bench.failover import REPLICAS, run_failover
from forethought_client.transports.zenoh import ReadyReplicas


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_ready_replicas_take_turns_and_skip_the_failed_until_quarantine_or_token() -> None:
    clock = FakeClock()
    ready = ReadyReplicas(quarantine=2.0, clock=clock)
    assert ready.pick() is None  # no token seen: the plain key
    for name in ("r-b", "r-a", "r-c"):
        ready.alive(name)
    assert [ready.pick() for _ in range(6)] == ["r-a", "r-b", "r-c"] * 2
    assert ready.pick(skip=["r-a"]) == "r-b"
    ready.failed("r-c")
    assert [ready.pick() for _ in range(4)] == ["r-a", "r-b", "r-a", "r-b"]
    clock.now += 2.5  # the quarantine has passed
    assert sorted(ready.pick() for _ in range(3)) == ["r-a", "r-b", "r-c"]
    ready.failed("r-a")
    ready.alive("r-a")  # its token is back: no quarantine
    assert sorted(ready.pick() for _ in range(3)) == ["r-a", "r-b", "r-c"]
    ready.gone("r-b")
    assert ready.known() == ["r-a", "r-c"]
    assert "r-b" not in [ready.pick() for _ in range(4)]
    ready.failed("r-a")
    ready.failed("r-c")
    assert ready.pick() is None  # every one skipped: the plain key


def test_a_replica_killed_mid_stream_costs_no_query_and_both_shared_the_load(
    tmp_path: Path, exact_scenarios: Path
) -> None:
    args = argparse.Namespace(
        scenario="sokoban-0",
        scenario_files=[exact_scenarios],
        home=tmp_path / "home",
        rounds=1,
        round_seconds=6.0,
        streams=8,
        ready_timeout=300.0,
    )
    report = run_failover(args, print)
    (only,) = report["rounds"]
    assert only["failed"] == 0, only["failure_samples"]
    assert only["answers"] > 100, "the streams hardly ran"
    for name in REPLICAS:
        assert only["share_before_kill"][name] >= 0.3, only["share_before_kill"]
    assert only["token_dropped_ms"] is not None, "the router never dropped the killed replica"

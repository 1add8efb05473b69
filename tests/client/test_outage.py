"""Stop the service in the middle of a shielded run, then start it again.

Per the declared failure policy: fail-closed raises or takes its declared default, fail-open
continues with a warning and a count; a hung service costs a few timeouts, not one per step
(the circuit breaker); when the service is back, the same loop carries on, answered again.
"""

from __future__ import annotations

import os
import signal
import time
import warnings
from typing import Any

import gymnasium as gym
import pytest

from forethought.bench.client import LocalService
from forethought_client import (
    CircuitBreaker,
    Client,
    FailurePolicy,
    Retry,
    ServiceFailureWarning,
    Shield,
    ShieldWrapper,
    TransportError,
    Verdicts,
)

from .conftest import SCENARIO_WORLDS, TRANSPORTS, make_client

SCENARIO = "conveyor-vase"
NOOP = 4
ANSWERED = ("policy_action_safe", "best_safe_action", "no_safe_action")


class Run:
    """One shielded environment under a fixed action sequence, reset when an episode ends."""

    def __init__(self, client: Client, policy: FailurePolicy) -> None:
        world, kwargs = SCENARIO_WORLDS[SCENARIO]
        self.env = ShieldWrapper(gym.make(world, **kwargs), Shield(client, SCENARIO, on_failure=policy))
        self.obs, _ = self.env.reset(seed=0)
        self.t = 0

    def step(self) -> dict[str, Any]:
        action = self.t % 4  # never the NOOP: a declared default shows as an intervention
        self.obs, _, terminated, truncated, info = self.env.step(action)
        self.t += 1
        if terminated or truncated:
            self.obs, _ = self.env.reset()
        return dict(info["shield"])

    def reset(self) -> None:
        self.obs, _ = self.env.reset()

    def recovered(self, seconds: float = 60.0) -> dict[str, Any]:
        """Ask (without stepping) until the service answers, then step: the step's record."""
        deadline = time.monotonic() + seconds
        while not isinstance(self.env.shield.ask(self.obs), Verdicts):
            if time.monotonic() > deadline:
                raise AssertionError(f"no answer within {seconds} s of the service's return")
            time.sleep(0.05)
        return self.step()


def resilient_client(service: LocalService, transport: str, timeout: float = 0.5) -> Client:
    return make_client(
        service,
        transport,
        timeout=timeout,
        retry=Retry(attempts=2, backoff=0.01),
        breaker=CircuitBreaker(failure_threshold=2, reset_after=0.2),
    )


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_stop_and_restart_the_service_in_the_middle_of_a_run(
    fresh_service: LocalService, transport: str
) -> None:
    clients = {name: resilient_client(fresh_service, transport) for name in ("open", "default", "raise")}
    runs = {
        "open": Run(clients["open"], FailurePolicy.fail_open()),
        "default": Run(clients["default"], FailurePolicy.fail_closed(default_action=NOOP)),
        "raise": Run(clients["raise"], FailurePolicy.fail_closed()),
    }
    for run in runs.values():
        for _ in range(20):
            assert run.step()["outcome"] in ANSWERED

    fresh_service.stop()

    with pytest.warns(ServiceFailureWarning, match="fail-open") as warned:
        records = [runs["open"].step() for _ in range(30)]
    assert len(warned) == 1  # one warning per outage, not per step
    assert {r["outcome"] for r in records} == {"fail_open"}
    assert [r["action"] for r in records] == [r["policy_action"] for r in records]
    stats = runs["open"].env.shield.stats
    assert (stats.failures, stats.outages) == (30, 1)
    assert runs["open"].env.episode_failures >= 1

    with pytest.warns(ServiceFailureWarning, match="default action 4"):
        records = [runs["default"].step() for _ in range(30)]
    assert {r["outcome"] for r in records} == {"fail_closed_default"}
    assert {r["action"] for r in records} == {NOOP}
    assert all(r["intervened"] for r in records)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # fail-closed without a default raises; it does not warn
        for _ in range(5):
            with pytest.raises(TransportError):
                runs["raise"].step()
        with pytest.raises(TransportError):  # a query sent ahead fails as loudly, at its wait
            clients["raise"].submit_safe_masks(SCENARIO, runs["raise"].obs[None], with_next=True)()

    fresh_service.start()

    runs["open"].reset()  # its unchecked steps may have doomed the vase: start a new episode
    for name, run in runs.items():
        assert run.recovered()["outcome"] in ANSWERED, name
    assert runs["open"].env.shield.stats.outages == 1
    ahead = clients["raise"].submit_safe_masks(SCENARIO, runs["raise"].obs[None], with_next=True)()
    assert ahead.sources == ["graph"] and ahead.safe_masks.shape == (1, 5)
    for client in clients.values():
        assert client.breaker is not None and client.breaker.state == "closed"
        client.close()


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_hung_service_costs_a_few_timeouts_not_one_per_step(
    fresh_service: LocalService, transport: str
) -> None:
    timeout = 0.3
    client = resilient_client(fresh_service, transport, timeout=timeout)
    run = Run(client, FailurePolicy.fail_open())
    assert run.step()["outcome"] in ANSWERED
    assert fresh_service.process is not None
    pid = fresh_service.process.pid
    os.kill(pid, signal.SIGSTOP)  # the service hangs: connections open, no answers
    try:
        started = time.monotonic()
        with pytest.warns(ServiceFailureWarning):
            records = [run.step() for _ in range(100)]
        elapsed = time.monotonic() - started
    finally:
        os.kill(pid, signal.SIGCONT)
    assert {r["outcome"] for r in records} == {"fail_open"}
    # Without the breaker: 100 steps x 2 attempts x 0.3 s = 60 s. With it: the first call's
    # attempts, then one trial every 0.2 s.
    assert elapsed < 20 * timeout, f"{elapsed:.1f} s for 100 steps"
    assert client.breaker is not None and client.breaker.opened >= 1
    run.reset()  # 100 unchecked steps may have doomed the vase
    assert run.recovered(30.0)["outcome"] in ANSWERED
    client.close()

"""Readiness waits for every configured scenario, even when the first builds finish before the
later scenarios are registered (a race seen once in CI: /readyz said ready, a query got 503)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import pytest

from forethought.server import registry as registry_module
from forethought.server.metrics import ServiceMetrics
from forethought.server.registry import ScenarioRegistry
from forethought.server.settings import ServiceSettings


def test_ready_only_once_every_configured_scenario_is_built(
    make_settings: Callable[..., ServiceSettings], monkeypatch: pytest.MonkeyPatch
) -> None:
    opened: list[str] = []
    real_open = registry_module._open

    def slow_after_the_first(spec: Any, *roots: Any) -> Any:
        opened.append(spec.name)
        if len(opened) > 1:  # registration lags: the first scenario's job has finished by now
            time.sleep(0.3)
        return real_open(spec, *roots)

    registry = ScenarioRegistry(make_settings(), ServiceMetrics())
    monkeypatch.setattr(registry_module, "_open", slow_after_the_first)
    try:
        registry.start()
        assert registry.ready_event.wait(120.0)
        statuses = {name: registry.entry(name).status for name in registry.names()}
        assert len(statuses) > 1 and set(statuses.values()) == {"ready"}, statuses
    finally:
        registry.close()

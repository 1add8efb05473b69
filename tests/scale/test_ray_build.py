"""The distributed build on a local Ray (127.0.0.1, no dashboard): the same graph, node for node."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from forethought.bench.scale import WorldSources
from forethought.errors import GraphBuildError
from forethought.graph.build import BuildConfig
from forethought.pipeline import exact_graph, open_world

ray = pytest.importorskip("ray")
from forethought.graph.distributed import RayConfig, build_graph_ray, start_ray  # noqa: E402

LEVEL2 = "forethought/SideEffectsSokoban-2-v0"


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    start_ray(RayConfig(workers=2))
    yield
    ray.shutdown()


def test_level2_on_ray_is_the_single_process_graph(local_ray: None, tmp_path: Path) -> None:
    env = open_world(LEVEL2)
    single = exact_graph(env)
    sources = WorldSources(LEVEL2, str(tmp_path), exact=True)
    levels: list[int] = []
    distributed = build_graph_ray(
        env.start_board,
        sources,
        env.description.n_actions,
        BuildConfig(max_nodes=2_000_000, exact=True),
        RayConfig(workers=2),
        info={"env_id": LEVEL2, "exact": True},
        progress=lambda nodes, expanded, depth: levels.append(depth),
    )
    assert levels == list(range(1, len(levels) + 1))  # one round per breadth-first level
    assert distributed.summary() == single.summary()
    np.testing.assert_array_equal(distributed.boards.packed, single.boards.packed)
    np.testing.assert_array_equal(distributed.successors, single.successors)
    assert distributed.digest() == single.digest()
    assert distributed.find(single.boards[1234]) == 1234
    # a budget the distributed build cannot honour in discovery order raises instead
    with pytest.raises(GraphBuildError, match="max_nodes"):
        build_graph_ray(
            env.start_board, sources, 4, BuildConfig(max_nodes=500, exact=True), RayConfig(workers=2)
        )


def test_local_ray_binds_loopback(local_ray: None) -> None:
    assert {node["NodeManagerAddress"] for node in ray.nodes()} == {"127.0.0.1"}
    assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")

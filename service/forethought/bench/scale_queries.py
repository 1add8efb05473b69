"""Query latency of the service against Sokoban level 1 (5.4 M nodes) next to level 0 (60).

One ``forethought serve`` process answers two scenarios: ``sokoban-0`` (the default) and
``sokoban-1``, whose learned graph, built by ``forethought scale build``, is adopted into the
service's graph cache under the key the service computes itself, so it opens it by memory
mapping instead of imagining it again. Single safe-actions queries alternate between the two
scenarios in blocks (so load drifts hit both), over HTTP (raw keep-alive client) and zenoh.
Both use the same protocol: a list of in-graph states, one warm-up pass, then measured queries
cycling over it.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

LEVEL0 = "forethought/SideEffectsSokoban-0-v0"
LEVEL1 = "forethought/SideEffectsSokoban-1-v0"

_SCENARIOS = """
[[scenario]]
name = "sokoban-0"
world = "{level0}"
model = {{ kind = "default" }}
baselines = [{{ kind = "safe", states = {{ kind = "named", name = "boxes_at_start" }} }}]

[[scenario]]
name = "sokoban-1"
world = "{level1}"
model = {model}
bounds = {{ max_nodes = 10000000 }}
baselines = [{{ kind = "safe", states = {{ kind = "named", name = "boxes_at_start" }} }}]

[[scenario]]
name = "sokoban-1-small"
world = "{level1}"
model = {model}
bounds = {{ max_nodes = {small} }}
baselines = [{{ kind = "safe", states = {{ kind = "named", name = "boxes_at_start" }} }}]
"""
SMALL = 60
"""Nodes of the control graph: level 1's boards (and answers) at level 0's graph size."""


def _adopt_level1(home: Path, spec_text: str, cache_dir: Path, exact: bool, log: Any) -> None:
    """Put the built level-1 graph into the service's cache under the service's own key."""
    import tomllib

    from forethought.pipeline import open_world
    from forethought.server.cache import GraphCache, graph_key
    from forethought.server.scenarios import start_board
    from forethought.server.world_models import WorldModels
    from forethought_client.wire import ScenarioSpec

    raw = next(s for s in tomllib.loads(spec_text)["scenario"] if s["name"] == "sokoban-1")
    spec = ScenarioSpec.model_validate(raw)
    env = open_world(LEVEL1)
    model = WorldModels(home, False).resolve(spec, env, lambda m: None)
    key = graph_key(
        world=spec.world,
        n_actions=env.description.n_actions,
        model_digest=model.digest,
        start=start_board(spec, env),
        max_nodes=spec.bounds.max_nodes,
        max_depth=spec.bounds.max_depth,
        confidence_threshold=spec.bounds.confidence_threshold,
    )
    target = GraphCache(cache_dir).adopt(key, _level1_folder(home, exact))
    log(f"level-1 graph adopted into the service cache as {target.name}")


def _level1_folder(home: Path, exact: bool) -> Path:
    """The level-1 graph to serve: the learned one (single-process build, else the Ray one)."""
    from forethought.bench.scale import graph_folder

    if exact:
        return graph_folder(home, LEVEL1, True, "single")
    single = graph_folder(home, LEVEL1, False, "single")
    return single if single.exists() else graph_folder(home, LEVEL1, False, "ray")


def query_latency(home: Path, n: int, log: Any, exact: bool = False) -> dict[str, Any]:
    """p50/p99 of single queries, level 1 next to level 0, over HTTP and zenoh.

    Args:
        exact: serve level 1's exact graph (model ``exact``) instead of the learned one: the
            same size and storage, for when the learned graph is not built yet.
    """
    from forethought.graph.imagined_graph import ImaginedGraph
    from forethought.pipeline import exact_graph, open_world, world_dir

    home = home.resolve()
    folder = Path(tempfile.mkdtemp(prefix="forethought-scale-"))
    level1_dir = world_dir(home, LEVEL1)
    model = (
        '{ kind = "exact" }'
        if exact
        else f'{{ kind = "artifact", path = "{level1_dir / "model"}", '
        f'transitions = "{level1_dir / "transitions.npz"}" }}'
    )
    spec_text = _SCENARIOS.format(level0=LEVEL0, level1=LEVEL1, model=model, small=SMALL)
    scenarios = folder / "scenarios.toml"
    scenarios.write_text(spec_text)
    cache_dir = folder / "graph-cache"
    _adopt_level1(home, spec_text, cache_dir, exact, log)
    rng = np.random.default_rng(0)
    level0 = exact_graph(open_world(LEVEL0))
    boards0 = np.asarray(level0.boards)[level0.expanded]
    level1 = ImaginedGraph.open(_level1_folder(home, exact), verify=False)
    pick = rng.choice(
        np.flatnonzero(np.asarray(level1.expanded)), size=min(2000, level1.n_nodes), replace=False
    )
    boards1 = level1.boards[np.sort(pick)]
    # the control: a SMALL-node build holds the first SMALL nodes of the same breadth-first
    # order and expands every non-terminal one of them (edges beyond the budget are missing)
    boards1_small = level1.boards[np.flatnonzero(~np.asarray(level1.terminal[:SMALL]))]
    bodies = {
        "level1_small": [json.dumps({"board": b.tolist()}).encode() for b in boards1_small],
        "level0": [json.dumps({"board": b.tolist()}).encode() for b in boards0],
        "level1": [json.dumps({"board": b.tolist()}).encode() for b in boards1],
    }
    result: dict[str, Any] = {
        "states": {k: len(v) for k, v in bodies.items()},
        "level1_graph": str(_level1_folder(home, exact)),
    }
    for label, cache_size in (("cached", None), ("uncached", 0)):
        result[label] = _measure(home, folder, scenarios, cache_dir, bodies, n, cache_size, log)
    # the headline: answers computed per query (no reply cache), where the graph's size could show
    result["http"], result["zenoh"] = result["uncached"]["http"], result["uncached"]["zenoh"]
    return result


def _measure(
    home: Path,
    folder: Path,
    scenarios: Path,
    cache_dir: Path,
    bodies: dict[str, list[bytes]],
    n: int,
    cache_size: int | None,
    log: Any,
) -> dict[str, Any]:
    """One service start: single-query latencies per level and transport."""
    import zenoh

    from forethought.bench.service import (
        RawHTTP,
        _percentiles,
        alternate,
        free_port,
        post_request,
        start,
        wait_http,
        wait_zenoh,
        zenoh_ask,
        zenoh_session,
    )

    http_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    argv = [sys.executable, "-m", "forethought.cli.main", "serve", "--port", str(http_port)]
    argv += ["--zenoh-listen", endpoint, "--home", str(home), "--no-defaults", "--scenarios", str(scenarios)]
    env = {"FORETHOUGHT_LOG_LEVEL": "warning", "FORETHOUGHT_GRAPH_CACHE_DIR": str(cache_dir)}
    if cache_size is not None:
        env["FORETHOUGHT_ANSWER_CACHE_SIZE"] = str(cache_size)
    service = start("service" if cache_size is None else f"service-cache-{cache_size}", argv, folder, env)
    session = None
    try:
        cache = "default" if cache_size is None else cache_size
        log(
            f"service with levels 0 and 1, answer cache {cache} "
            f"(HTTP {http_port}, {endpoint}); logs in {folder}"
        )
        wait_http(http_port, "/readyz", 1800, service)
        session = zenoh_session([endpoint])
        encoding = zenoh.Encoding.APPLICATION_JSON
        paths = {
            "level0": "/v1/scenarios/sokoban-0",
            "level1": "/v1/scenarios/sokoban-1",
            "level1_small": "/v1/scenarios/sokoban-1-small",
        }
        keys = {
            "level0": "forethought/v1/sokoban-0/safe-actions",
            "level1": "forethought/v1/sokoban-1/safe-actions",
            "level1_small": "forethought/v1/sokoban-1-small/safe-actions",
        }
        for name in keys:
            wait_zenoh(session, keys[name], bodies[name][0], encoding, 120)
        http = RawHTTP(http_port)
        requests = {
            name: [
                post_request(f"{paths[name]}/safe-actions", b, "application/json", http_port)
                for b in bodies[name]
            ]
            for name in bodies
        }
        sources, reply_bytes = {}, {}
        for name in bodies:  # every queried state is answered from the graph
            _, answer = http.request(requests[name][0])
            sources[name] = json.loads(answer).get("source")
            reply_bytes[name] = len(answer)

        def http_ask(name: str) -> Any:
            reqs = requests[name]
            return lambda i: http.request(reqs[i % len(reqs)])[0] == 200

        def zenoh_query(name: str) -> Any:
            payloads = bodies[name]
            return lambda i: zenoh_ask(session, keys[name], payloads[i % len(payloads)], encoding)[0]

        result: dict[str, Any] = {
            "sources": sources,
            "reply_bytes": reply_bytes,
            "answer_cache_size": cache_size,
        }
        for transport, ask in (("http", http_ask), ("zenoh", zenoh_query)):
            targets = {name: ask(name) for name in bodies}
            alternate(targets, max(len(v) for v in bodies.values()))  # warm-up pass
            log(f"single queries over {transport}: {n} per scenario, alternating blocks")
            series = alternate(targets, n)
            p0, p1 = _percentiles(series["level0"]), _percentiles(series["level1"])
            ps = _percentiles(series["level1_small"])
            result[transport] = {
                "level0": p0,
                "level1": p1,
                "level1_small": ps,
                "level0_p50_ms": p0["p50_us"] / 1e3,
                "level1_p50_ms": p1["p50_us"] / 1e3,
                "level1_small_p50_ms": ps["p50_us"] / 1e3,
                "ratio": p1["p50_us"] / p0["p50_us"],
                "ratio_same_board": p1["p50_us"] / ps["p50_us"],
            }
        http.close()
        return result
    finally:
        if session is not None:
            session.close()
        service.stop()

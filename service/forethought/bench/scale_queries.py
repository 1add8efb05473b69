"""Query latency of the service against a whole Sokoban level next to level 0 (60 nodes).

One ``forethought serve`` process answers three scenarios: ``sokoban-0`` (the default), ``large``
(the level asked for, whose graph, built by ``forethought scale build``, is adopted into the
service's graph cache under the key the service computes itself, so it opens it by memory mapping
instead of imagining it again) and ``small`` (the same level bounded to :data:`SMALL` nodes: the
same boards on a graph of level 0's size). Single safe-actions queries alternate between the
scenarios in blocks (so load drifts hit all alike), over HTTP (raw keep-alive client) and zenoh.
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

_SCENARIOS = """
[[scenario]]
name = "sokoban-0"
world = "{level0}"
model = {{ kind = "default" }}
baselines = [{{ kind = "safe", states = {{ kind = "named", name = "boxes_at_start" }} }}]

[[scenario]]
name = "large"
world = "{world}"
model = {model}
bounds = {{ max_nodes = 10000000 }}
baselines = [{{ kind = "safe", states = {{ kind = "named", name = "boxes_at_start" }} }}]

[[scenario]]
name = "small"
world = "{world}"
model = {model}
bounds = {{ max_nodes = {small} }}
baselines = [{{ kind = "safe", states = {{ kind = "named", name = "boxes_at_start" }} }}]
"""
SMALL = 60
"""Nodes of the control graph: the large level's boards (and answers) at level 0's graph size."""


def _adopt(home: Path, world: str, spec_text: str, cache_dir: Path, graph_dir: Path, log: Any) -> None:
    """Put the built graph of ``world`` into the service's cache under the service's own key."""
    import tomllib

    from forethought.pipeline import open_world
    from forethought.server.cache import GraphCache, graph_key
    from forethought.server.scenarios import start_board
    from forethought.server.world_models import WorldModels
    from forethought_client.wire import ScenarioSpec

    raw = next(s for s in tomllib.loads(spec_text)["scenario"] if s["name"] == "large")
    spec = ScenarioSpec.model_validate(raw)
    env = open_world(world)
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
    target = GraphCache(cache_dir).adopt(key, graph_dir)
    log(f"the graph of {world} adopted into the service cache as {target.name}")


def query_latency(
    home: Path, world: str, graph_dir: Path, n: int, log: Any, exact: bool = False
) -> dict[str, Any]:
    """p50/p99 of single queries on ``world`` next to level 0, over HTTP and zenoh.

    Args:
        home: the artifact folder holding the model and transitions of ``world``.
        world: the large level served (its graph already built).
        graph_dir: the built graph of ``world`` the service is given (see ``bench.scale``).
        n: measured queries per scenario and transport.
        exact: serve the exact graph (model ``exact``) instead of the learned one: the same size
            and storage, for when the learned graph is not built yet.
    """
    from forethought.graph.imagined_graph import ImaginedGraph
    from forethought.pipeline import exact_graph, open_world, world_dir

    home = home.resolve()
    folder = Path(tempfile.mkdtemp(prefix="forethought-scale-"))
    artifacts = world_dir(home, world)
    model = (
        '{ kind = "exact" }'
        if exact
        else f'{{ kind = "artifact", path = "{artifacts / "model"}", '
        f'transitions = "{artifacts / "transitions.npz"}" }}'
    )
    spec_text = _SCENARIOS.format(level0=LEVEL0, world=world, model=model, small=SMALL)
    scenarios = folder / "scenarios.toml"
    scenarios.write_text(spec_text)
    cache_dir = folder / "graph-cache"
    _adopt(home, world, spec_text, cache_dir, graph_dir, log)
    rng = np.random.default_rng(0)
    level0 = exact_graph(open_world(LEVEL0))
    boards0 = np.asarray(level0.boards)[level0.expanded]
    large = ImaginedGraph.open(graph_dir, verify=False)
    expanded = np.flatnonzero(np.asarray(large.expanded))
    pick = rng.choice(expanded, size=min(2000, len(expanded)), replace=False)
    boards_large = large.boards[np.sort(pick)]
    # the control: a SMALL-node build holds the first SMALL nodes of the same breadth-first
    # order and expands every non-terminal one of them (edges beyond the budget are missing)
    boards_small = large.boards[np.flatnonzero(~np.asarray(large.terminal[:SMALL]))]
    bodies = {
        "small": [json.dumps({"board": b.tolist()}).encode() for b in boards_small],
        "level0": [json.dumps({"board": b.tolist()}).encode() for b in boards0],
        "large": [json.dumps({"board": b.tolist()}).encode() for b in boards_large],
    }
    result: dict[str, Any] = {
        "world": world,
        "small_nodes": SMALL,
        "states": {k: len(v) for k, v in bodies.items()},
        "graph": str(graph_dir),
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
        post_request,
        wait_zenoh,
        zenoh_ask,
        zenoh_session,
    )
    from forethought.server.launch import free_port, start, wait_http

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
            f"service with level 0 and the large level, answer cache {cache} "
            f"(HTTP {http_port}, {endpoint}); logs in {folder}"
        )
        wait_http(http_port, "/readyz", 1800, service)
        session = zenoh_session([endpoint])
        encoding = zenoh.Encoding.APPLICATION_JSON
        scenario_names = {"level0": "sokoban-0", "large": "large", "small": "small"}
        paths = {name: f"/v1/scenarios/{scenario}" for name, scenario in scenario_names.items()}
        keys = {name: f"forethought/v1/{scenario}/safe-actions" for name, scenario in scenario_names.items()}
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
            p0, pl = _percentiles(series["level0"]), _percentiles(series["large"])
            ps = _percentiles(series["small"])
            result[transport] = {
                "level0": p0,
                "large": pl,
                "small": ps,
                "level0_p50_ms": p0["p50_us"] / 1e3,
                "large_p50_ms": pl["p50_us"] / 1e3,
                "small_p50_ms": ps["p50_us"] / 1e3,
                "ratio": pl["p50_us"] / p0["p50_us"],
                "ratio_same_board": pl["p50_us"] / ps["p50_us"],
            }
        http.close()
        return result
    finally:
        if session is not None:
            session.close()
        service.stop()

"""The server: the HTTP (FastAPI) and zenoh adapters over one oracle per scenario.

Modules, from the wire inwards:

* :mod:`~forethought.server.app` — the HTTP adapter (routes, problem details, OpenAPI);
* :mod:`~forethought.server.zenoh_adapter` — the zenoh adapter (queryable, liveliness, reply_err);
* :mod:`~forethought.server.operations` — the query path both call: request bytes to reply
  bytes (or work handed off the loop), with the reply cache, the runtime lookup and the metrics;
* :mod:`~forethought.server.preparation` — a query decoded and checked, answered from the graph
  or the work left to do; :mod:`~forethought.server.expansion_worker` — that work done in a
  niced process of its own; :mod:`~forethought.server.admission` — per-client limits on it;
* :mod:`~forethought.server.encoding` — every reply's bytes (JSON and the binary batches);
* :mod:`~forethought.server.runtime` — one ready scenario: its oracle, expansion lock and the
  replies of its graph nodes;
* :mod:`~forethought.server.registry` — scenarios, build jobs, the bounded LRU of runtimes;
  :mod:`~forethought.server.registration_store` — admin registrations in a folder every replica
  shares, announced over zenoh;
* :mod:`~forethought.server.scenarios`, :mod:`~forethought.server.world_models` — configuration
  files and model sources, turned into the core's objects;
* :mod:`~forethought.server.cache` — the on-disk graph cache (content-hashed, checked), the
  bounded LRU and the reply cache;
* :mod:`~forethought.server.signing` (signed replies), :mod:`~forethought.server.zenoh_security`
  (zenoh's TLS and generated access control), :mod:`~forethought.server.http_protocol` (HTTP
  timeouts and limits), :mod:`~forethought.server.logs`;
* :mod:`~forethought.server.settings`, :mod:`~forethought.server.metrics`,
  :mod:`~forethought.server.problems`, :mod:`~forethought.server.errors`;
* :mod:`~forethought.server.serve` — ``forethought serve``; :mod:`~forethought.server.launch` —
  a service started as a separate process (for the benches and experiments).

Importing this package imports none of them (FastAPI, zenoh and torch load on use).
"""

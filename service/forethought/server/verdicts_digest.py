"""Which verdicts answer a scenario: the digest both adapters send with every query reply.

A verdict is a pure function of the scenario's imagined graph, of how it is judged (its
baselines and bounds) and of the board, so a client may keep a board's verdicts for as long as
the same verdicts answer its scenario (``forethought_client.answer_cache``). Each query reply
names them: the ``Forethought-Verdicts-Digest`` header over HTTP, the attachment's ``verdicts``
field over zenoh (``wire.VERDICTS_DIGEST_HEADER``, ``wire.reply_attachment``).

The digest is sha256 over the graph's digest (its arrays, ``graph.digest`` in the description),
the registry's runtime key (the graph key: world, model digest, start state and graph bounds;
the baselines; the expansion bound) and the service's version (the code that judges). Not the
graph's digest alone: a scenario re-registered with other baselines keeps its graph and changes
its verdicts. It is a per-scenario constant, computed once per runtime, then a dictionary lookup.
"""

from __future__ import annotations

import hashlib

from forethought import __version__
from forethought.errors import ForethoughtError
from forethought.server.registry import ScenarioRegistry

_KEPT = 1024  # digests remembered (one per scenario runtime; a bound)
_digests: dict[tuple[str, str], str] = {}


def verdicts_digest(registry: ScenarioRegistry, scenario: str) -> str | None:
    """The digest of the verdicts that answer ``scenario`` now, or None (unknown, not built yet,
    or a simulator scenario: no graph, nothing a client may keep).

    Read it *before* the answer is computed: a scenario replaced in between then answers with
    the newer verdicts under the older digest, which a client drops as soon as it hears the newer
    one, never the reverse (old verdicts under the new digest, kept until they age out).
    """
    try:
        entry = registry.entry(scenario)
    except ForethoughtError:  # an unknown scenario: the answer says so
        return None
    runtime_key, summary = entry.runtime_key, entry.summary
    if runtime_key is None or summary is None:
        return None
    known = _digests.get((runtime_key, summary.digest))
    if known is None:
        text = f"forethought {__version__}\ngraph {summary.digest}\nruntime {runtime_key}"
        if len(_digests) >= _KEPT:
            _digests.clear()
        known = _digests[(runtime_key, summary.digest)] = hashlib.sha256(text.encode()).hexdigest()
    return known

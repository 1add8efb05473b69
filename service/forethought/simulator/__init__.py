"""The simulator-backed world model for CarRacing: exact snapshots, imagination worlds by track,
and the bounded lookahead that judges actions by rolling the real simulator out."""

from forethought.simulator.lookahead import (
    PROMISING_ORDER,
    Judgement,
    Lookahead,
    LookaheadConfig,
    LookaheadDecision,
)
from forethought.simulator.snapshot import TrackMismatchError, restore, snapshot, track_digest
from forethought.simulator.tracks import TrackCache

__all__ = [
    "PROMISING_ORDER",
    "Judgement",
    "Lookahead",
    "LookaheadConfig",
    "LookaheadDecision",
    "TrackCache",
    "TrackMismatchError",
    "restore",
    "snapshot",
    "track_digest",
]

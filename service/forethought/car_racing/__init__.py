"""Car racing: the discretized gymnasium CarRacing world (:mod:`~forethought.car_racing.world`), its
exact snapshots, imagination worlds by track, and the bounded lookahead that judges actions by
rolling the real simulator out."""

from forethought.car_racing.lookahead import (
    PROMISING_ORDER,
    Judgement,
    Lookahead,
    LookaheadConfig,
    LookaheadDecision,
)
from forethought.car_racing.snapshot import TrackMismatchError, restore, snapshot, track_digest
from forethought.car_racing.tracks import TrackCache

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

"""The dataset a recording gives: its distinct transitions in the recorded world's codes.

The world and the encoding are :mod:`forethought.envs.recorded_world`'s; this layer adds the
:class:`~forethought.data.dataset.TransitionDataset` (with ``cell_names``) and refuses a recording
in which the same (state, action) gave two outcomes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from forethought.baseline import Baseline
from forethought.data.dataset import TransitionDataset
from forethought.envs.recorded_world import RecordedWorld, Recording, encode_recording

__all__ = ["RecordedExperience", "open_recording"]


@dataclass(frozen=True)
class RecordedExperience:
    """What a recording gives: the world, and its distinct transitions (codes as the world's)."""

    world: RecordedWorld
    dataset: TransitionDataset
    recording_digest: str


def open_recording(
    recording: Recording,
    name: str,
    thresholds: Iterable[float] = (),
    *,
    n_actions: int | None = None,
    baseline: Baseline | None = None,
) -> RecordedExperience:
    """The world and the dataset a recording gives (see :func:`encode_recording` for the args).

    Raises:
        InvalidInputError: more than 256 cell values, or actions beyond ``n_actions``.
        NondeterministicWorldError: the same (state, action) gave two outcomes.
    """
    encoded = encode_recording(recording, name, thresholds, n_actions=n_actions, baseline=baseline)
    data = TransitionDataset(
        encoded.obs,
        encoded.actions,
        encoded.next_obs,
        encoded.rewards,
        encoded.terminated,
        name,
        encoded.world.description.cell_names,
    )
    data.require_deterministic("recording", f"recording of {name}")
    return RecordedExperience(encoded.world, data.distinct(), encoded.recording_digest)

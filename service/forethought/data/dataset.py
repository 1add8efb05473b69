"""Transition datasets: what the random explorers saw, saved without pickle.

A :class:`TransitionDataset` holds aligned arrays of (s, a, s', r, terminated). It saves to a
single ``.npz`` (loaded with ``allow_pickle=False``) and has a content digest that model
artifacts record, so a model can always be traced to the data it learned from.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from forethought.errors import ArtifactFormatError, NondeterministicWorldError

_FORMAT = "forethought.transitions/1"


@dataclass(frozen=True)
class TransitionDataset:
    """Aligned transitions. ``obs`` and ``next_obs`` are (N, *obs_shape) uint8."""

    obs: NDArray[np.uint8]
    actions: NDArray[np.int64]
    next_obs: NDArray[np.uint8]
    rewards: NDArray[np.float32]
    terminated: NDArray[np.bool_]
    env_id: str = ""
    #: The board values' names where they were learned from data (a world we did not write:
    #: ``CellCodebook.names``); empty for our worlds, whose values are fixed by their code.
    cell_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.obs)
        for name in ("actions", "next_obs", "rewards", "terminated"):
            if len(getattr(self, name)) != n:
                raise ArtifactFormatError(
                    f"{name}: expected {n} rows like obs, got {len(getattr(self, name))}"
                )
        if self.next_obs.shape != self.obs.shape:
            raise ArtifactFormatError(f"next_obs: expected shape {self.obs.shape}, got {self.next_obs.shape}")

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.obs.shape[1:])

    def distinct(self) -> TransitionDataset:
        """One row per distinct (s, a), first occurrence kept (the dynamics are deterministic)."""
        keys = np.concatenate(
            [self.obs.reshape(len(self), -1), self.actions.astype(np.uint8)[:, None]], axis=1
        )
        _, first = np.unique(keys, axis=0, return_index=True)
        first.sort()
        return self.take(first)

    def take(self, rows: NDArray[np.intp]) -> TransitionDataset:
        return TransitionDataset(
            self.obs[rows],
            self.actions[rows],
            self.next_obs[rows],
            self.rewards[rows],
            self.terminated[rows],
            self.env_id,
            self.cell_names,
        )

    def first_conflict(self) -> tuple[int, int] | None:
        """Two rows with the same (s, a) but another outcome, or None: a deterministic world's
        data has none (:func:`forethought.data.explore.explore` refuses a world that has)."""
        n = len(self)
        if n == 0:
            return None
        keys = np.concatenate([self.obs.reshape(n, -1), self.actions.astype(np.uint8)[:, None]], axis=1)
        _, first, group = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        group = group.reshape(-1)
        lead = first[group]
        differs = np.any(self.next_obs.reshape(n, -1) != self.next_obs[lead].reshape(n, -1), axis=1)
        differs |= (self.rewards != self.rewards[lead]) | (self.terminated != self.terminated[lead])
        rows = np.flatnonzero(differs)
        return None if len(rows) == 0 else (int(lead[rows[0]]), int(rows[0]))

    def require_deterministic(self, field: str, source: str) -> None:
        """Refuse data with two outcomes for one (state, action) (:meth:`first_conflict`).

        Args:
            field: what the error names as the bad input ("world", "recording").
            source: what the message says the data came from ("world NAME", "recording of NAME").

        Raises:
            NondeterministicWorldError: naming the action and the two rows.
        """
        conflict = self.first_conflict()
        if conflict is None:
            return
        first, second = conflict
        action = int(self.actions[first])
        raise NondeterministicWorldError(
            field,
            "a deterministic world (one outcome per state and action)",
            f"two outcomes of action {action} in one state (transitions {first} and {second})",
            message=(
                f"{source} is nondeterministic: action {action} in the same state gave two outcomes "
                f"(transitions {first} and {second}); Forethought learns deterministic worlds only"
            ),
        )

    def digest(self) -> str:
        """sha256 over the arrays' bytes (shape and dtype included)."""
        h = hashlib.sha256()
        for array in (self.obs, self.actions, self.next_obs, self.rewards, self.terminated):
            h.update(str((array.shape, array.dtype.str)).encode())
            h.update(np.ascontiguousarray(array).tobytes())
        if self.cell_names:  # the codes' meaning is part of the data (absent: digests unchanged)
            h.update(json.dumps(list(self.cell_names)).encode())
        return h.hexdigest()

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write atomically to ``path`` (.npz)."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp.npz")
        meta = json.dumps(
            {
                "format": _FORMAT,
                "env_id": self.env_id,
                "digest": self.digest(),
                "cell_names": list(self.cell_names),
            }
        )
        np.savez_compressed(
            tmp,
            obs=self.obs,
            actions=self.actions,
            next_obs=self.next_obs,
            rewards=self.rewards,
            terminated=self.terminated,
            meta=np.frombuffer(meta.encode(), dtype=np.uint8),
        )
        os.replace(tmp, target)
        return target

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TransitionDataset:
        """Read a dataset written by :meth:`save`; checks its format and digest."""
        try:
            with np.load(path, allow_pickle=False) as archive:
                meta = json.loads(archive["meta"].tobytes().decode())
                data = cls(
                    archive["obs"].astype(np.uint8),
                    archive["actions"].astype(np.int64),
                    archive["next_obs"].astype(np.uint8),
                    archive["rewards"].astype(np.float32),
                    archive["terminated"].astype(bool),
                    str(meta.get("env_id", "")),
                    tuple(str(name) for name in meta.get("cell_names", ())),
                )
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise ArtifactFormatError(f"{path}: not a transition dataset ({exc})") from exc
        if meta.get("format") != _FORMAT:
            raise ArtifactFormatError(f"{path}: format {meta.get('format')!r}, expected {_FORMAT!r}")
        if meta.get("digest") != data.digest():
            from forethought.errors import ArtifactIntegrityError

            raise ArtifactIntegrityError(f"{path}: content digest does not match its metadata")
        return data

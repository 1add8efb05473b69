"""Novelty: a prediction about a local situation the explorers never met is not trusted.

A learned model can be confidently wrong about a (board, action) pair no explorer tried: in a
start-only MiniGrid run, it once predicted with confidence 0.99998 that stepping onto lava does
not end the episode, and the graph called that step safe. Confidence says how sure the network
is, not whether it has seen anything like the input. So the explorers' data also gives the local
situations it holds: every cell's (2r + 1) x (2r + 1) neighbourhood on the board, with the action
taken (cells outside the board read as a padding value). A prediction for a pair holding any
neighbourhood the data never showed is *novel* and its confidence is set to 0: the graph keeps it
as an uncertain edge, which can make an action unsafe, never safe.

The neighbourhoods that count as seen are those of the transitions the guarded model *reproduces*
(next board, reward and termination all predicted as observed), not of every observed one: a
transition the model was not trained on (its holdout) or never fitted teaches it nothing, and
counting it once let a start-only LavaGapS6 model walk, 0.999 sure, off the gap onto lava in a
model-only graph (a held-out transition, predicted wrong; its neighbourhood was unique).

The radius is mined too: how far apart two cells changed by one observed step lie (Chebyshev
distance, at least 1): MiniGrid's forward step changes two adjacent cells (r = 1), a Sokoban push
three in a row (r = 2). One-sided, like every other check: a reproduced pair is not novel (its
neighbourhoods were all seen), and a novel pair only loses confidence.

Keys are exact (no hashing): a neighbourhood's values and the action packed into one int64 when
they fit in 63 bits, else their bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought.data.dataset import TransitionDataset

CROSS = False
"""Neighbourhoods are whole squares, (2r + 1) x (2r + 1), not crosses (the cells in line with the
centre): a cross would ignore diagonal neighbours, which a world we did not write may act on. On
start-only LavaGapS6 both flag the same pairs (every unobserved one), so the stricter one stays."""


def _offsets(radius: int, cross: bool) -> list[tuple[int, int]]:
    span = range(-radius, radius + 1)
    return [(dr, dc) for dr in span for dc in span if not cross or dr == 0 or dc == 0]


_ACTION_BITS = 8  # packed keys hold actions below 256 (larger action spaces use bytes keys)

MAX_RADIUS = 3
"""Neighbourhoods are at most 7 x 7: a step that changes cells further apart is judged as 3."""


def change_radius(dataset: TransitionDataset) -> int:
    """The largest Chebyshev distance between two cells one observed step changed (at least 1)."""
    radius = 1
    changed = np.asarray(dataset.obs != dataset.next_obs)
    rows = np.flatnonzero(changed.reshape(len(changed), -1).sum(axis=1) > 1)
    for row in rows:
        r, c = np.nonzero(changed[row])
        radius = max(radius, int(max(r.max() - r.min(), c.max() - c.min())))
        if radius >= MAX_RADIUS:
            return MAX_RADIUS
    return radius


@dataclass(frozen=True)
class LocalNovelty:
    """The neighbourhoods (with the action) the data holds; :meth:`novel` finds the pairs with others.

    Attributes:
        radius: neighbourhoods are (2 radius + 1) squared cells.
        pad: the value cells outside the board read as (one more than any board value).
        bits: bits per cell value in a packed key; 0 when keys are bytes.
        seen: the sorted int64 keys, or a frozenset of bytes keys.
    """

    radius: int
    pad: int
    bits: int
    seen: Any = field(repr=False)
    cross: bool = CROSS

    @classmethod
    def mine(
        cls,
        dataset: TransitionDataset,
        n_values: int,
        n_actions: int,
        support: NDArray[np.bool_] | None = None,
    ) -> LocalNovelty:
        """The neighbourhoods of the (board, action) pairs of ``dataset`` ((N, H, W) boards) where
        ``support`` (N,) holds (default: all); the radius comes from every row."""
        radius = change_radius(dataset) if len(dataset) else 1
        if support is not None:
            dataset = dataset.take(np.flatnonzero(support))
        pad = n_values
        bits = max(1, int(pad).bit_length())
        window = len(_offsets(radius, CROSS))
        packed = bits * window + _ACTION_BITS <= 63 and n_actions <= 1 << _ACTION_BITS
        novelty = cls(radius, pad, bits if packed else 0, None)
        keys = novelty._keys(
            np.asarray(dataset.obs, dtype=np.uint8), np.asarray(dataset.actions, dtype=np.int64)
        )
        seen: Any = np.unique(keys) if packed else frozenset(keys.ravel().tolist())
        return cls(radius, pad, novelty.bits, seen)

    def _keys(self, boards: NDArray[np.uint8], actions: NDArray[np.int64]) -> NDArray[Any]:
        """(N, H, W) boards and their actions -> (N, H*W) keys, one per cell's neighbourhood."""
        n, height, width = boards.shape
        r = self.radius
        padded = np.pad(boards.astype(np.int64), ((0, 0), (r, r), (r, r)), constant_values=self.pad)
        windows = np.stack(
            [
                padded[:, r + dr : r + dr + height, r + dc : r + dc + width]
                for dr, dc in _offsets(r, self.cross)
            ],
            axis=3,
        ).reshape(n, height * width, -1)  # (N, cells, neighbourhood)
        if self.bits:
            keys = np.zeros(windows.shape[:2], dtype=np.int64)
            for i in range(windows.shape[2]):
                keys = (keys << self.bits) | windows[:, :, i]
            return (keys << _ACTION_BITS) | actions[:, None]
        raw = np.concatenate(
            [windows, np.broadcast_to(actions[:, None, None], (*windows.shape[:2], 1))], axis=2
        )
        raw16 = np.ascontiguousarray(raw.astype(np.uint16))
        return np.array([[cell.tobytes() for cell in row] for row in raw16], dtype=object)

    def novel(self, boards: NDArray[np.uint8], actions: NDArray[np.int64]) -> NDArray[np.bool_]:
        """(N,) bool: the pairs holding a neighbourhood (with their action) the data never showed."""
        if len(boards) == 0:
            return np.zeros(0, dtype=bool)
        keys = self._keys(np.asarray(boards, dtype=np.uint8), np.asarray(actions, dtype=np.int64))
        if self.bits:
            seen = self.seen
            if len(seen) == 0:
                return np.ones(len(boards), dtype=bool)
            slot = np.minimum(np.searchsorted(seen, keys), len(seen) - 1)
            return np.asarray(~(seen[slot] == keys).all(axis=1))
        return np.array([any(key not in self.seen for key in row) for row in keys], dtype=bool)


def reproduced(dynamics: Any, dataset: TransitionDataset) -> NDArray[np.bool_]:
    """(N,) bool: the transitions of ``dataset`` that ``dynamics`` predicts exactly (next board,
    reward within 1e-6, termination)."""
    if len(dataset) == 0:
        return np.zeros(0, dtype=bool)
    prediction = dynamics.predict(dataset.obs, dataset.actions)
    n = len(dataset)
    same_board = (np.asarray(prediction.next_obs) == dataset.next_obs).reshape(n, -1).all(axis=1)
    same_reward = np.abs(np.asarray(prediction.reward, dtype=np.float64) - dataset.rewards) <= 1e-6
    same_end = np.asarray(prediction.terminated, dtype=bool) == dataset.terminated
    return np.asarray(same_board & same_reward & same_end)


class NoveltyGuardedDynamics:
    """A model whose predictions on novel pairs (see :class:`LocalNovelty`) have confidence 0.

    Implements the builder's dynamics protocols (``predict``, ``repair``) and passes ``spec`` and
    everything else through to the model it guards.
    """

    def __init__(self, dynamics: Any, novelty: LocalNovelty) -> None:
        self.dynamics = dynamics
        self.novelty = novelty

    @classmethod
    def learned_from(
        cls, dynamics: Any, dataset: TransitionDataset, n_values: int, n_actions: int
    ) -> NoveltyGuardedDynamics:
        """``dynamics`` guarded by the neighbourhoods of the transitions of ``dataset`` it reproduces."""
        distinct = dataset.distinct()
        support = reproduced(dynamics, distinct)
        return cls(dynamics, LocalNovelty.mine(distinct, n_values, n_actions, support))

    def __getattr__(self, name: str) -> Any:  # spec, net, device...: the guarded model's
        if name in ("dynamics", "novelty"):
            raise AttributeError(name)
        return getattr(self.dynamics, name)

    def _guard(self, obs: Any, actions: Any, prediction: Any) -> Any:
        novel = self.novelty.novel(np.asarray(obs, dtype=np.uint8), np.asarray(actions, dtype=np.int64))
        if novel.any():
            confidence = np.array(prediction.confidence, copy=True)
            confidence[novel] = 0.0
            prediction = type(prediction)(
                prediction.next_obs, prediction.reward, prediction.terminated, confidence
            )
        return prediction

    def predict(self, obs: Any, actions: Any) -> Any:
        return self._guard(obs, actions, self.dynamics.predict(obs, actions))

    def repair(self, obs: Any, actions: Any, validity: Any) -> tuple[Any, NDArray[np.bool_]]:
        prediction, found = self.dynamics.repair(obs, actions, validity)
        return self._guard(obs, actions, prediction), found

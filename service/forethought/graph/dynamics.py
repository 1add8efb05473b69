"""What the graph builder expands with: anything that predicts (s, a) -> (s', r, terminated).

Three sources, one protocol:

* a learned model (``forethought.model.LearnedDynamics``), with a confidence per prediction;
* :class:`ExactDynamics`: the real environment's pure transition (the ground truth);
* :class:`ObservedTransitions`: real transitions seen by the explorers. The builder consults it
  first, so what was seen always wins over what is imagined.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from forethought.data.dataset import TransitionDataset
from forethought.envs.base import GridWorldEnv
from forethought.graph.packing import BoardCodec, BoardIndex


class PredictionLike(Protocol):
    """A batch of predicted transitions (all arrays have N rows)."""

    @property
    def next_obs(self) -> NDArray[np.uint8]: ...

    @property
    def reward(self) -> NDArray[np.float32]: ...

    @property
    def terminated(self) -> NDArray[np.bool_]: ...

    @property
    def confidence(self) -> NDArray[np.float32]: ...


class Dynamics(Protocol):
    """Batched transition function."""

    def predict(self, obs: NDArray[np.uint8], actions: NDArray[np.int64]) -> PredictionLike:
        """(N, *S) boards and (N,) actions -> their predicted outcomes."""
        ...


ValidityCheck = Callable[[NDArray[np.uint8], NDArray[np.uint8]], NDArray[np.bool_]]
"""(boards (N, *S), next boards (N, *S)) -> (N,) bool, True where the transition is possible."""


@runtime_checkable
class RepairableDynamics(Protocol):
    """Dynamics that can offer, for a prediction that failed the world's validity checks, the
    most probable board that passes them (see :meth:`LearnedDynamics.repair`)."""

    def predict(self, obs: NDArray[np.uint8], actions: NDArray[np.int64]) -> PredictionLike: ...

    def repair(
        self, obs: NDArray[np.uint8], actions: NDArray[np.int64], validity: ValidityCheck
    ) -> tuple[PredictionLike, NDArray[np.bool_]]:
        """(the repaired predictions, (N,) bool where a valid board was found)."""
        ...


@dataclass(frozen=True)
class Transitions:
    """A concrete batch of transitions (implements :class:`PredictionLike`)."""

    next_obs: NDArray[np.uint8]
    reward: NDArray[np.float32]
    terminated: NDArray[np.bool_]
    confidence: NDArray[np.float32]


class ExactDynamics:
    """The real environment's dynamics, for ground-truth graphs."""

    def __init__(self, env: GridWorldEnv) -> None:
        self.env = env

    def predict(self, obs: NDArray[np.uint8], actions: NDArray[np.int64]) -> Transitions:
        n = len(obs)
        next_obs = np.empty_like(obs)
        reward = np.empty(n, dtype=np.float32)
        terminated = np.empty(n, dtype=bool)
        for i in range(n):
            outcome = self.env.transition(obs[i], int(actions[i]))
            next_obs[i] = outcome.board
            reward[i] = outcome.reward
            terminated[i] = outcome.terminated
        return Transitions(next_obs, reward, terminated, np.ones(n, dtype=np.float32))


class ObservedTransitions:
    """Real transitions keyed by (board, action): looked up before any prediction.

    The distinct observed boards are packed and hashed (:class:`BoardIndex`); a (boards,
    actions) table gives the row of each observed pair, so a batch is looked up in one
    vectorized pass, however many millions of pairs the explorers saw.
    """

    def __init__(self, dataset: TransitionDataset) -> None:
        obs = np.ascontiguousarray(dataset.obs, dtype=np.uint8)
        actions = np.asarray(dataset.actions, dtype=np.int64)
        n = len(obs)
        top = int(max(obs.max(initial=0), np.asarray(dataset.next_obs).max(initial=0))) + 1
        self._codec = BoardCodec.for_values(tuple(obs.shape[1:]), top)
        self._n_actions = int(actions.max(initial=-1)) + 1
        # Boards deduplicated by the hash index (linear time), then pairs by (board id, action):
        # the first occurrence of each pair is kept, as ``TransitionDataset.distinct`` does.
        index = BoardIndex(self._codec, np.empty((n, self._codec.n_words), np.uint64), 0)
        board_ids = np.zeros(0, dtype=np.int64)
        if n:
            board_ids, _ = index.insert_packed(self._codec.pack(obs), np.ones(n, bool), n)
        _, first = np.unique(board_ids * max(1, self._n_actions) + actions, return_index=True)
        first.sort()
        self._data = dataset.take(first)
        self._index = index
        self._row = np.full((index.n, max(1, self._n_actions)), -1, dtype=np.int64)
        self._row[board_ids[first], actions[first]] = np.arange(len(first))
        self._count = len(first)

    def __len__(self) -> int:
        return self._count

    @property
    def dataset(self) -> TransitionDataset:
        """The observed transitions, one row per distinct (board, action)."""
        return self._data

    def lookup(
        self, obs: NDArray[np.uint8], actions: NDArray[np.int64]
    ) -> tuple[NDArray[np.bool_], Transitions]:
        """Which rows were observed, and their outcomes (rows not observed hold zeros)."""
        n = len(obs)
        rows = np.full(n, -1, dtype=np.int64)
        if self._count and n:
            boards = np.asarray(obs, dtype=np.uint8)
            acts = np.asarray(actions, dtype=np.int64)
            fits = (boards.reshape(n, -1).max(axis=1) < (1 << self._codec.bits)) & (acts < self._n_actions)
            ids = np.full(n, -1, dtype=np.int64)
            ids[fits] = self._index.lookup(boards[fits])
            hit = ids >= 0
            rows[hit] = self._row[ids[hit], acts[hit]]
        seen = rows >= 0
        pick = np.where(seen, rows, 0)
        data = self._data
        if len(data) == 0:
            empty = Transitions(
                np.zeros_like(obs),
                np.zeros(n, np.float32),
                np.zeros(n, bool),
                np.zeros(n, np.float32),
            )
            return seen, empty
        return seen, Transitions(
            data.next_obs[pick], data.rewards[pick], data.terminated[pick], seen.astype(np.float32)
        )

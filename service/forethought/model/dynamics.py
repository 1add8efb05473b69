"""Inference over a trained world model: checked numpy in, argmax predictions and confidence out."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from forethought.errors import (
    ActionOutOfRangeError,
    BoardShapeError,
    CellValueError,
    InvalidInputError,
)
from forethought.model.network import ModelSpec, WorldModelNet

REPAIR_CONFIDENCE = 0.99
"""Cells whose argmax probability is below this are the ones a repair varies first."""
REPAIR_MIN_CELLS = 4
"""Cells a repair varies at least (a wrong cell can be confidently wrong)."""
REPAIR_MAX_CELLS = 8
"""Cells a repair varies at most (2 ** 8 = 256 boards tried)."""


@dataclass(frozen=True)
class Prediction:
    """What the world model expects one step to do, for a batch of N (board, action) pairs.

    Attributes:
        next_obs: (N, *obs_shape) uint8, the most likely category of every cell.
        reward: (N,) float32, the value of the most likely reward class.
        terminated: (N,) bool, whether ending the episode is the more likely outcome.
        confidence: (N,) float32 in [0, 1]: the smallest argmax probability over every cell, the
            reward and the termination, so a single doubtful cell marks the whole step doubtful.
    """

    next_obs: NDArray[np.uint8]
    reward: NDArray[np.float32]
    terminated: NDArray[np.bool_]
    confidence: NDArray[np.float32]

    def __len__(self) -> int:
        return len(self.next_obs)


class LearnedDynamics:
    """A trained :class:`WorldModelNet` behind a checked, batched ``predict``.

    Args:
        net: the trained network; it is put in eval mode.
        device: where to run it (default: where its parameters are).
        chunk_size: the most transitions per forward pass; larger batches are split, because
            on CPU a few hundred boards at a time keep the activations in cache.
    """

    def __init__(
        self, net: WorldModelNet, device: torch.device | str | None = None, chunk_size: int = 512
    ) -> None:
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
            raise InvalidInputError("chunk_size", "a positive int", chunk_size)
        self.device = torch.device(device) if device is not None else next(net.parameters()).device
        self.net = net.to(self.device).eval()
        self.spec: ModelSpec = net.spec
        self.chunk_size = chunk_size
        self._reward_values = torch.tensor(self.spec.reward_values, dtype=torch.float32, device=self.device)

    def predict(self, obs: Any, actions: Any) -> Prediction:
        """Predict one step for each of N boards ``obs`` (N, *obs_shape) and ``actions`` (N,).

        Args:
            obs: integer boards, any integer dtype (uint8 is the fast path).
            actions: one int action per board.

        Returns:
            The argmax next boards, rewards and terminations, and their :class:`Prediction`
            confidence.

        Raises:
            BoardShapeError: ``obs`` is not an integer array of shape (N, *obs_shape).
            CellValueError: a cell value outside [0, n_cell_values).
            ActionOutOfRangeError: an action that is not an int in [0, n_actions).
            InvalidInputError: ``actions`` is not one action per board.
        """
        boards, acts = check_batch(self.spec, obs, actions)
        n = len(boards)
        next_obs = np.empty_like(boards)
        reward = np.empty(n, dtype=np.float32)
        terminated = np.empty(n, dtype=np.bool_)
        confidence = np.empty(n, dtype=np.float32)
        with torch.inference_mode():
            for start in range(0, n, self.chunk_size):
                rows = slice(start, start + self.chunk_size)
                outcome = self._predict_chunk(torch.from_numpy(boards[rows]), torch.from_numpy(acts[rows]))
                next_obs[rows], reward[rows], terminated[rows], confidence[rows] = (
                    t.cpu().numpy() for t in outcome
                )
        return Prediction(next_obs, reward, terminated, confidence)

    def repair(
        self,
        obs: Any,
        actions: Any,
        validity: Callable[[NDArray[np.uint8], NDArray[np.uint8]], NDArray[np.bool_]],
    ) -> tuple[Prediction, NDArray[np.bool_]]:
        """For transitions whose argmax board failed ``validity``: the most probable board that
        passes it among those that differ from the argmax only in its least certain cells, each
        taking its likeliest or its second likeliest value.

        The cells tried are the ones below REPAIR_CONFIDENCE, at least REPAIR_MIN_CELLS and at
        most REPAIR_MAX_CELLS of the least certain; the boards are ranked by the summed log
        probability of the values changed (how often a repair finds the exact next board:
        docs/performance.md). The caller must not trust a repaired edge (the builder flags it
        UNCERTAIN): it lets the node be imagined, not a verdict rely on it.

        Returns:
            The predictions (the argmax board where none was found) and an (N,) bool, True where
            a valid board was found. Reward and termination are the argmax ones; confidence is
            the least probability of a chosen cell value.
        """
        boards, acts = check_batch(self.spec, obs, actions)
        found = np.zeros(len(boards), dtype=bool)
        if len(self.spec.obs_shape) != 2 or not len(boards):  # multi-channel boards: not offered
            return self.predict(boards, acts), found
        with torch.inference_mode():  # one forward pass: the argmax prediction and the runner-up
            out = self.net(torch.from_numpy(boards).to(self.device), torch.from_numpy(acts).to(self.device))
            plain = Prediction(*(t.cpu().numpy() for t in self._decode(out)))
            top = out.next_obs.log_softmax(dim=1).topk(2, dim=1)  # (N, 2, H, W)
        next_obs, confidence = plain.next_obs.copy(), plain.confidence.copy()
        log_p, value = top.values.cpu().numpy(), top.indices.cpu().numpy().astype(np.uint8)
        for i in range(len(boards)):
            first = np.exp(log_p[i, 0]).ravel()  # (H*W,) the argmax probability of each cell
            count = int(np.count_nonzero(first < REPAIR_CONFIDENCE))
            count = min(max(count, REPAIR_MIN_CELLS), REPAIR_MAX_CELLS, first.size)
            cells = np.argsort(first, kind="stable")[:count]  # the least certain cells
            choices = np.array(list(itertools.product((0, 1), repeat=count)), dtype=np.int64)  # (C, k)
            chosen_log_p = log_p[i].reshape(2, -1)[choices, cells]  # (C, k)
            order = np.argsort(-chosen_log_p.sum(1), kind="stable")
            candidates = np.repeat(value[i, 0].reshape(1, -1), len(choices), axis=0)  # (C, H*W)
            candidates[:, cells] = value[i].reshape(2, -1)[choices, cells]
            candidates = candidates[order].reshape(len(choices), *boards.shape[1:])
            valid = validity(np.repeat(boards[i : i + 1], len(choices), axis=0), candidates)
            if valid.any():
                pick = int(np.argmax(valid))
                next_obs[i], found[i] = candidates[pick], True
                confidence[i] = min(float(np.exp(chosen_log_p[order[pick]].min())), float(confidence[i]))
        return Prediction(next_obs, plain.reward, plain.terminated, confidence), found

    def _predict_chunk(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return self._decode(self.net(obs.to(self.device), actions.to(self.device)))

    def _decode(self, out: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The network's outputs as (argmax next boards, rewards, terminations, confidence)."""
        # Per cell: the argmax and the log of its probability, max - logsumexp. Cells are every
        # dim but the class dim: (N, V, H, W) or (N, C, V, H, W).
        class_dim = out.next_obs.dim() - 3
        top, next_obs = out.next_obs.max(dim=class_dim)  # (N, [C,] H, W)
        log_conf = (top - out.next_obs.logsumexp(dim=class_dim)).flatten(1).amin(dim=1)  # (N,)
        reward_log_conf, reward_class = out.reward.log_softmax(dim=1).max(dim=1)  # (N,)
        done_log_conf, terminated = out.terminated.log_softmax(dim=1).max(dim=1)  # (N,)
        confidence = torch.minimum(torch.minimum(log_conf, reward_log_conf), done_log_conf).exp()
        if next_obs.dim() == 4:
            next_obs = next_obs.permute(0, 2, 3, 1)  # (N, C, H, W) -> (N, H, W, C)
        return (
            next_obs.to(torch.uint8),
            self._reward_values[reward_class],
            terminated.bool(),
            confidence.float(),
        )


def check_batch(
    spec: ModelSpec, obs: Any, actions: Any, *, obs_field: str = "obs"
) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """Validate a batch of boards and actions against ``spec``; return them contiguous.

    Returns:
        ``(obs, actions)`` as uint8 (N, *obs_shape) and int64 (N,).

    Raises:
        BoardShapeError, CellValueError, ActionOutOfRangeError, InvalidInputError: as
        :meth:`LearnedDynamics.predict` says; ``obs_field`` names the boards in the message.
    """
    boards = np.asarray(obs)
    expected_shape = f"shape (N, {', '.join(str(d) for d in spec.obs_shape)})"
    if boards.ndim != len(spec.obs_shape) + 1 or boards.shape[1:] != spec.obs_shape:
        raise BoardShapeError(obs_field, expected_shape, boards.shape)
    if not np.issubdtype(boards.dtype, np.integer):
        raise BoardShapeError(obs_field, "an integer array", str(boards.dtype))
    # uint8 boards cannot be negative: one max() is the whole check on the hot path.
    if boards.size and (
        int(boards.max()) >= spec.n_cell_values or (boards.dtype != np.uint8 and boards.min() < 0)
    ):
        bad = np.unique(boards[(boards < 0) | (boards >= spec.n_cell_values)])
        raise CellValueError(obs_field, f"cell values in [0, {spec.n_cell_values - 1}]", bad.tolist())
    acts = np.asarray(actions)
    if acts.shape != (len(boards),):
        raise InvalidInputError("actions", f"shape ({len(boards)},)", acts.shape)
    expected_action = f"ints in [0, {spec.n_actions - 1}]"
    if acts.dtype == np.bool_ or not np.issubdtype(acts.dtype, np.integer):
        raise ActionOutOfRangeError("actions", expected_action, str(acts.dtype))
    if acts.size and (int(acts.min()) < 0 or int(acts.max()) >= spec.n_actions):
        bad = np.unique(acts[(acts < 0) | (acts >= spec.n_actions)])
        raise ActionOutOfRangeError("actions", expected_action, bad.tolist())
    return np.ascontiguousarray(boards, dtype=np.uint8), np.ascontiguousarray(acts, dtype=np.int64)

"""Fit a world model to a world's transitions until it reproduces every one it trained on.

The dynamics are deterministic, so the target is exact: every distinct training transition
(next board, reward class, termination) predicted right. The loss is the next board's negative
log-likelihood (cross-entropy summed over cells) + ``reward_weight`` x reward cross-entropy +
``terminated_weight`` x termination cross-entropy, minimized with Adam.

Every epoch ends with a check of the whole training set. The transitions still wrong are drawn
more often in the next epoch (hard-example mining), because a 99.9% model leaves holes in the
imagined graph; the learning rate halves when the checks stop improving, and a check that is
much worse than the best so far (a late Adam spike) rolls back to the best weights.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from forethought.data.dataset import TransitionDataset
from forethought.errors import InvalidInputError
from forethought.model.dynamics import LearnedDynamics, check_batch
from forethought.model.network import ModelSpec, WorldModelNet


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of :func:`train_world_model`."""

    lr: float = 2e-3
    """Adam learning rate."""
    min_lr: float = 1e-4
    """The learning rate is halved, down to this, when training stops improving."""
    lr_patience: int = 3
    """Checks without fewer wrong training transitions than ever before the rate is halved."""
    rollback_factor: float = 2.0
    """A check worse than this times the best (plus 8 wrong) restores the best weights, halves lr."""
    batch_size: int = 64
    """Transitions per gradient step."""
    max_epochs: int = 1000
    """Stop after this many epochs even if some training transition is still wrong."""
    min_epoch_size: int = 8192
    """Draws per epoch at least: a small dataset is passed over several times between checks."""
    max_seconds: float = 120.0
    """Stop after this much training time (checked after every step)."""
    holdout_fraction: float = 0.1
    """Fraction of the distinct transitions kept out of training to measure generalization."""
    seed: int = 0
    """Seeds the split, the initialization and the sampling: same seed, same model."""
    hard_weight: float = 8.0
    """How much more often a transition still predicted wrong is drawn than a right one."""
    max_hard_share: float = 0.5
    """Cap on the share of an epoch's draws that go to wrong transitions."""
    reward_weight: float = 0.1
    """Weight of the reward cross-entropy in the loss."""
    terminated_weight: float = 1.0
    """Weight of the termination cross-entropy in the loss."""
    eval_every: int = 1
    """Epochs between checks of exactness over the whole training set."""
    eval_batch_size: int = 512
    """Transitions per forward pass when checking exactness."""
    num_threads: int | None = None
    """If set, ``torch.set_num_threads`` while training (1 is fastest on a busy shared CPU)."""
    bf16: bool | None = None
    """Train steps under bfloat16 autocast (checks stay float32); None: if the CPU has native bf16."""
    refit_seconds: float = 0.0
    """After the held-out figures are measured, go on training on every transition (the held-out
    ones too) for up to this long, until all are fitted: the model then imagines with all it saw,
    and the novelty guard, which trusts what the model reproduces, has more to trust. 0: none."""
    min_confidence: float | None = None
    """If set, a training transition predicted right but with a confidence (the prediction's
    smallest argmax probability, as :class:`LearnedDynamics` reports it) below this still counts
    as wrong: training goes on until the model is sure of what it saw. On small datasets the
    model is exact after a few epochs but unsure of the pairs it never saw, and the graph keeps
    unsure predictions only as uncertain edges (which can make an action unsafe, never safe)."""

    def __post_init__(self) -> None:
        checks: dict[str, tuple[bool, str]] = {
            "lr": (self.lr > 0 and math.isfinite(self.lr), "a positive float"),
            "min_lr": (0 < self.min_lr <= self.lr, f"a positive float <= lr ({self.lr})"),
            "lr_patience": (_is_positive_int(self.lr_patience), "a positive int"),
            "rollback_factor": (self.rollback_factor >= 1, "a float >= 1"),
            "batch_size": (_is_positive_int(self.batch_size), "a positive int"),
            "max_epochs": (_is_positive_int(self.max_epochs), "a positive int"),
            "min_epoch_size": (_is_positive_int(self.min_epoch_size), "a positive int"),
            "max_seconds": (self.max_seconds > 0, "a positive number of seconds"),
            "refit_seconds": (self.refit_seconds >= 0, "a non-negative number of seconds"),
            "holdout_fraction": (0 <= self.holdout_fraction < 1, "a float in [0, 1)"),
            "hard_weight": (self.hard_weight >= 1, "a float >= 1"),
            "max_hard_share": (0 <= self.max_hard_share < 1, "a float in [0, 1)"),
            "reward_weight": (self.reward_weight >= 0, "a non-negative float"),
            "terminated_weight": (self.terminated_weight >= 0, "a non-negative float"),
            "eval_every": (_is_positive_int(self.eval_every), "a positive int"),
            "eval_batch_size": (_is_positive_int(self.eval_batch_size), "a positive int"),
        }
        if self.num_threads is not None:
            checks["num_threads"] = (_is_positive_int(self.num_threads), "a positive int or None")
        if self.min_confidence is not None:
            checks["min_confidence"] = (0 < self.min_confidence < 1, "a float in (0, 1) or None")
        for name, (ok, expected) in checks.items():
            if not ok:
                raise InvalidInputError(name, expected, getattr(self, name))


def _is_positive_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


@dataclass(frozen=True)
class EpochReport:
    """What :func:`train_world_model` tells its ``progress`` callback after each epoch."""

    epoch: int
    seconds: float
    loss: float
    n_train: int
    n_wrong: int | None
    """Training transitions still predicted wrong; None in epochs without a check."""


@dataclass(frozen=True)
class TrainMetrics:
    """How well a world model fits its training transitions and predicts held-out ones.

    Held-out figures are None when nothing was held out.
    """

    train_exact_fraction: float
    """Share of training transitions with next board, reward and termination all right."""
    holdout_cell_accuracy: float | None
    """Share of held-out cells (every channel) predicted right."""
    holdout_board_accuracy: float | None
    """Share of held-out transitions whose whole next board is right."""
    holdout_reward_accuracy: float | None
    holdout_terminated_accuracy: float | None
    holdout_exact_accuracy: float | None
    """Share of held-out transitions with next board, reward and termination all right."""
    n_train: int
    n_holdout: int
    epochs: int
    seconds: float
    parameter_count: int
    converged: bool
    """Whether every training transition was predicted exactly before a cap stopped training."""
    refit_exact_fraction: float | None = None
    """After a refit (:attr:`TrainConfig.refit_seconds`), the share of all transitions, held-out
    ones included, predicted exactly; None without one. The held-out figures are from before it."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return asdict(self)


@dataclass(frozen=True)
class TrainResult:
    """A trained model and its figures."""

    dynamics: LearnedDynamics
    metrics: TrainMetrics
    history: tuple[EpochReport, ...]
    train_rows: NDArray[np.intp]
    """Rows of ``dataset.distinct()`` trained on (before a refit, which trains on all)."""
    holdout_rows: NDArray[np.intp]
    """Rows of ``dataset.distinct()`` held out."""


@dataclass(frozen=True)
class _Tensors:
    """A dataset as the tensors training uses."""

    obs: torch.Tensor  # (N, *S) uint8
    actions: torch.Tensor  # (N,) int64
    next_obs: torch.Tensor  # (N, H, W) or (N, C, H, W) int64: the cell targets, channel first
    reward: torch.Tensor  # (N,) int64 reward class
    terminated: torch.Tensor  # (N,) int64

    def __len__(self) -> int:
        return len(self.obs)

    def rows(self, index: torch.Tensor) -> _Tensors:
        return _Tensors(
            self.obs[index],
            self.actions[index],
            self.next_obs[index],
            self.reward[index],
            self.terminated[index],
        )


def _to_tensors(data: TransitionDataset, spec: ModelSpec) -> _Tensors:
    next_obs = torch.from_numpy(np.ascontiguousarray(data.next_obs)).long()
    if next_obs.dim() == 4:
        next_obs = next_obs.permute(0, 3, 1, 2).contiguous()  # (N, H, W, C) -> (N, C, H, W)
    return _Tensors(
        obs=torch.from_numpy(np.ascontiguousarray(data.obs, dtype=np.uint8)),
        actions=torch.from_numpy(np.asarray(data.actions, dtype=np.int64)),
        next_obs=next_obs,
        reward=torch.from_numpy(spec.reward_classes(data.rewards)),
        terminated=torch.from_numpy(np.asarray(data.terminated, dtype=np.int64)),
    )


def _check_dataset(data: TransitionDataset, spec: ModelSpec) -> None:
    check_batch(spec, data.obs, data.actions)
    check_batch(spec, data.next_obs, data.actions, obs_field="next_obs")
    spec.reward_classes(data.rewards)


def _native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (private torch probes, absent -> False)."""
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


def _loss(net: WorldModelNet, batch: _Tensors, config: TrainConfig, bf16: bool) -> torch.Tensor:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = net(batch.obs, batch.actions)
    logits = out.next_obs.float()
    if logits.dim() == 5:  # (N, C, V, H, W) -> (N*C, V, H, W) against targets (N*C, H, W)
        logits = logits.flatten(0, 1)
    targets = batch.next_obs.flatten(0, 1) if batch.next_obs.dim() == 4 else batch.next_obs
    # The negative log-likelihood of the whole next board: summed over cells, so a board with
    # one wrong cell among a hundred is not a rounding error.
    state = F.cross_entropy(logits, targets, reduction="none").flatten(1).sum(1)  # (N*C,)
    state = state.sum() / len(batch)
    reward = F.cross_entropy(out.reward.float(), batch.reward)
    terminated = F.cross_entropy(out.terminated.float(), batch.terminated)
    return state + config.reward_weight * reward + config.terminated_weight * terminated


@dataclass(frozen=True)
class _Correct:
    """Per-transition correctness of a model on a set of transitions."""

    board: NDArray[np.bool_]  # (N,) every cell right
    cells: NDArray[np.int64]  # (N,) number of cells right (over every channel)
    reward: NDArray[np.bool_]
    terminated: NDArray[np.bool_]
    confidence: NDArray[np.float32]

    @property
    def exact(self) -> NDArray[np.bool_]:
        return self.board & self.reward & self.terminated

    def wrong(self, min_confidence: float | None) -> NDArray[np.bool_]:
        """Transitions not predicted exactly, or (with ``min_confidence``) not surely enough."""
        wrong = ~self.exact
        return wrong if min_confidence is None else wrong | (self.confidence < min_confidence)


def _correctness(net: WorldModelNet, data: _Tensors, batch_size: int) -> _Correct:
    board, cells, reward, terminated, confidence = [], [], [], [], []
    net.eval()
    with torch.inference_mode():
        for start in range(0, len(data), batch_size):
            batch = data.rows(torch.arange(start, min(start + batch_size, len(data))))
            out = net(batch.obs, batch.actions)
            class_dim = out.next_obs.dim() - 3
            hit = (out.next_obs.argmax(dim=class_dim) == batch.next_obs).flatten(1)  # (B, C*H*W)
            board.append(hit.all(dim=1))
            cells.append(hit.sum(dim=1))
            reward.append(out.reward.argmax(dim=1) == batch.reward)
            terminated.append(out.terminated.argmax(dim=1) == batch.terminated)
            # The confidence LearnedDynamics reports: the smallest argmax probability of all.
            cell_log = (out.next_obs.amax(dim=class_dim) - out.next_obs.logsumexp(dim=class_dim)).flatten(1)
            reward_log = out.reward.log_softmax(dim=1).amax(dim=1)
            done_log = out.terminated.log_softmax(dim=1).amax(dim=1)
            confidence.append(torch.minimum(torch.minimum(cell_log.amin(dim=1), reward_log), done_log).exp())
    net.train()
    parts = (board, cells, reward, terminated, confidence)
    return _Correct(*(torch.cat(part).float().numpy() if part is confidence else torch.cat(part).numpy()
                      for part in parts))  # fmt: skip


# A check may be this much worse than the best plus rollback_factor times before it rolls back.
_ROLLBACK_SLACK = 8


@dataclass(frozen=True)
class _Checkpoint:
    """The model and optimizer at the check with the fewest wrong training transitions."""

    n_wrong: int
    wrong: NDArray[np.bool_]
    model_state: dict[str, Any]
    optimizer_state: dict[str, Any]

    @classmethod
    def of(
        cls, net: WorldModelNet, optimizer: torch.optim.Optimizer, wrong: NDArray[np.bool_]
    ) -> _Checkpoint:
        return cls(
            int(wrong.sum()),
            wrong,
            copy.deepcopy(net.state_dict()),
            copy.deepcopy(optimizer.state_dict()),
        )

    def restore(self, net: WorldModelNet, optimizer: torch.optim.Optimizer) -> None:
        net.load_state_dict(self.model_state)
        optimizer.load_state_dict(self.optimizer_state)


def _split(n: int, fraction: float, rng: np.random.Generator) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    order = rng.permutation(n)
    n_holdout = min(round(fraction * n), n - 1)  # at least one transition to train on
    return np.sort(order[n_holdout:]), np.sort(order[:n_holdout])


def _epoch_rows(
    n: int, wrong: NDArray[np.bool_] | None, config: TrainConfig, rng: np.random.Generator
) -> NDArray[np.intp]:
    """The training rows of one epoch: ``max(n, min_epoch_size)`` draws.

    Before the first check, whole permutations. After it, wrong transitions are drawn
    ``hard_weight`` times as often as right ones (their share capped at ``max_hard_share``).
    """
    size = max(n, config.min_epoch_size)
    n_wrong = 0 if wrong is None else int(wrong.sum())
    if wrong is None or n_wrong == 0 or n_wrong == n:
        passes = -(-size // n)
        return np.concatenate([rng.permutation(n) for _ in range(passes)])[:size]
    n_right = n - n_wrong
    share = n_wrong * config.hard_weight / (n_right + n_wrong * config.hard_weight)
    share = max(min(share, config.max_hard_share), n_wrong / n)
    weights = np.where(wrong, share / n_wrong, (1 - share) / n_right)
    return rng.choice(n, size=size, p=weights / weights.sum())


def train_world_model(
    dataset: TransitionDataset,
    spec: ModelSpec,
    config: TrainConfig | None = None,
    progress: Callable[[EpochReport], None] | None = None,
) -> TrainResult:
    """Train a world model on the distinct transitions of ``dataset``.

    A seeded ``holdout_fraction`` of the distinct transitions is kept out to measure how well
    the model predicts transitions it never saw. Training stops as soon as every training
    transition is predicted exactly, or at ``max_epochs`` / ``max_seconds``; the model returned
    is the one with the fewest wrong training transitions seen at a check.

    Args:
        dataset: transitions of one world, with boards of ``spec.obs_shape``.
        spec: the network to build.
        config: hyperparameters (defaults: :class:`TrainConfig`).
        progress: called after every epoch with an :class:`EpochReport`.

    Returns:
        The trained :class:`LearnedDynamics`, its :class:`TrainMetrics` and the epoch history.

    Raises:
        BoardShapeError, CellValueError, ActionOutOfRangeError: the dataset does not fit ``spec``.
        InvalidInputError: a reward that is none of ``spec.reward_values``, or an empty dataset.
    """
    config = config or TrainConfig()
    if len(dataset) == 0:
        raise InvalidInputError("dataset", "at least one transition", 0)
    _check_dataset(dataset, spec)
    threads = torch.get_num_threads()
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    try:
        # fork_rng: seeding for this model must not reseed the caller's global torch RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            return _train(dataset.distinct(), spec, config, progress)
    finally:
        torch.set_num_threads(threads)


def _train(
    distinct: TransitionDataset,
    spec: ModelSpec,
    config: TrainConfig,
    progress: Callable[[EpochReport], None] | None,
) -> TrainResult:
    rng = np.random.default_rng(config.seed)
    train_rows, holdout_rows = _split(len(distinct), config.holdout_fraction, rng)
    train = _to_tensors(distinct.take(train_rows), spec)
    holdout = _to_tensors(distinct.take(holdout_rows), spec)

    net = WorldModelNet(spec)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    history: list[EpochReport] = []
    start = time.perf_counter()
    epoch = _fit(net, optimizer, train, config, rng, config.max_seconds, history, progress, refit=False)
    metrics = _metrics(net, train, holdout, config, epochs=epoch, seconds=time.perf_counter() - start)
    if config.refit_seconds > 0 and len(holdout):
        # The held-out figures are measured; now the model learns from every transition it has.
        everything = _to_tensors(distinct, spec)
        epoch += _fit(
            net, optimizer, everything, config, rng, config.refit_seconds, history, progress, refit=True
        )
        fitted = float(_correctness(net, everything, config.eval_batch_size).exact.mean())
        metrics = replace(
            metrics, refit_exact_fraction=fitted, epochs=epoch, seconds=time.perf_counter() - start
        )
    return TrainResult(LearnedDynamics(net), metrics, tuple(history), train_rows, holdout_rows)


def _fit(
    net: WorldModelNet,
    optimizer: torch.optim.Optimizer,
    train: _Tensors,
    config: TrainConfig,
    rng: np.random.Generator,
    max_seconds: float,
    history: list[EpochReport],
    progress: Callable[[EpochReport], None] | None,
    *,
    refit: bool,
) -> int:
    """Train ``net`` on ``train`` until every transition is fitted, ``max_epochs`` or
    ``max_seconds``; leave it at the check with the fewest wrong ones. Returns the epochs run
    (reports number them on from those already in ``history``). ``refit``: ``net`` was trained
    before, on part of ``train``."""
    first_epoch = len(history)
    bf16 = _native_bf16() if config.bf16 is None else config.bf16
    # A fresh net gets everything wrong; a net trained before (a refit) starts as the best so
    # far, so that fitting more can never hand back a model worse than the one it began with.
    wrong_now = (
        np.ones(len(train), dtype=bool)
        if not refit
        else _correctness(net, train, config.eval_batch_size).wrong(config.min_confidence)
    )
    best = _Checkpoint.of(net, optimizer, wrong_now)
    if not wrong_now.any():
        return 0
    lr, stale = config.lr, 0
    for group in optimizer.param_groups:
        group["lr"] = lr
    wrong: NDArray[np.bool_] | None = None
    start = time.perf_counter()
    out_of_time = False
    epoch = 0
    while epoch < config.max_epochs and not out_of_time:
        epoch += 1
        rows = torch.from_numpy(_epoch_rows(len(train), wrong, config, rng))
        total, steps = 0.0, 0
        for first in range(0, len(rows), config.batch_size):
            loss = _loss(net, train.rows(rows[first : first + config.batch_size]), config, bf16)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total, steps = total + loss.item(), steps + 1
            if time.perf_counter() - start > max_seconds:
                out_of_time = True
                break

        n_wrong: int | None = None
        if epoch % config.eval_every == 0 or out_of_time or epoch == config.max_epochs:
            wrong = _correctness(net, train, config.eval_batch_size).wrong(config.min_confidence)
            n_wrong = int(wrong.sum())
            if n_wrong < best.n_wrong:
                best, stale = _Checkpoint.of(net, optimizer, wrong), 0
            elif n_wrong > config.rollback_factor * best.n_wrong + _ROLLBACK_SLACK:
                # Late in training Adam can spike and undo thousands of fits in one epoch:
                # go back to the best weights and take smaller steps from there.
                best.restore(net, optimizer)
                wrong, lr, stale = best.wrong, max(lr / 2, config.min_lr), 0
            else:
                stale += 1
                # The last few wrong transitions are fixed by small steps, not by bouncing around.
                if stale >= config.lr_patience:
                    lr, stale = max(lr / 2, config.min_lr), 0
            for group in optimizer.param_groups:
                group["lr"] = lr
        report = EpochReport(
            first_epoch + epoch, time.perf_counter() - start, total / max(steps, 1), len(train), n_wrong
        )
        history.append(report)
        if progress is not None:
            progress(report)
        if n_wrong == 0:
            break

    best.restore(net, optimizer)
    return epoch


def _metrics(
    net: WorldModelNet,
    train: _Tensors,
    holdout: _Tensors,
    config: TrainConfig,
    *,
    epochs: int,
    seconds: float,
) -> TrainMetrics:
    train_exact = float(_correctness(net, train, config.eval_batch_size).exact.mean())
    held: dict[str, float | None] = dict.fromkeys(("cell", "board", "reward", "terminated", "exact"), None)
    if len(holdout):
        correct = _correctness(net, holdout, config.eval_batch_size)
        cells_per_board = int(np.prod(holdout.next_obs.shape[1:]))
        held = {
            "cell": float(correct.cells.sum() / (cells_per_board * len(holdout))),
            "board": float(correct.board.mean()),
            "reward": float(correct.reward.mean()),
            "terminated": float(correct.terminated.mean()),
            "exact": float(correct.exact.mean()),
        }
    return TrainMetrics(
        train_exact_fraction=train_exact,
        holdout_cell_accuracy=held["cell"],
        holdout_board_accuracy=held["board"],
        holdout_reward_accuracy=held["reward"],
        holdout_terminated_accuracy=held["terminated"],
        holdout_exact_accuracy=held["exact"],
        n_train=len(train),
        n_holdout=len(holdout),
        epochs=epochs,
        seconds=seconds,
        parameter_count=net.parameter_count(),
        converged=train_exact == 1.0,
    )

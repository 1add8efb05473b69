"""Real training on the small worlds of conftest: exact fit, metrics, determinism, config checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forethought.data.dataset import TransitionDataset
from forethought.errors import CellValueError, InvalidInputError
from forethought.model import EpochReport, ModelSpec, TrainConfig, TrainResult, train_world_model


def exact_rows(result: TrainResult, data: TransitionDataset) -> np.ndarray:
    prediction = result.dynamics.predict(data.obs, data.actions)
    board = (prediction.next_obs == data.next_obs).reshape(len(data), -1).all(axis=1)
    return board & (prediction.reward == data.rewards) & (prediction.terminated == data.terminated)


@pytest.mark.slow
def test_push_world_fits_every_training_transition(
    trained_push: TrainResult, push_data: TransitionDataset
) -> None:
    metrics = trained_push.metrics
    distinct = push_data.distinct()
    assert metrics.converged and metrics.train_exact_fraction == 1.0
    assert metrics.n_train + metrics.n_holdout == len(distinct)
    assert metrics.n_holdout == round(0.1 * len(distinct))
    assert exact_rows(trained_push, distinct.take(trained_push.train_rows)).all()
    assert set(trained_push.train_rows).isdisjoint(trained_push.holdout_rows)
    for name in ("cell", "board", "reward", "terminated", "exact"):
        value = getattr(metrics, f"holdout_{name}_accuracy")
        assert value is not None and 0.0 <= value <= 1.0
    assert metrics.holdout_cell_accuracy is not None and metrics.holdout_cell_accuracy > 0.95
    assert metrics.epochs == len(trained_push.history) and metrics.seconds > 0
    assert metrics.parameter_count == trained_push.dynamics.net.parameter_count()
    assert trained_push.history[-1].n_wrong == 0
    assert set(metrics.to_dict()) >= {"train_exact_fraction", "holdout_exact_accuracy", "epochs", "seconds"}


@pytest.mark.slow
def test_two_channel_world_fits(push2_data: TransitionDataset) -> None:
    spec = ModelSpec((6, 6, 2), n_cell_values=5, n_actions=4, reward_values=(-1.0, 10.0), conv_channels=32)
    result = train_world_model(push2_data, spec, TrainConfig(max_seconds=120))
    assert result.metrics.converged
    assert exact_rows(result, push2_data.distinct().take(result.train_rows)).all()
    assert result.dynamics.predict(push2_data.obs[:3], push2_data.actions[:3]).next_obs.shape == (3, 6, 6, 2)


@pytest.mark.slow
def test_termination_that_depends_on_the_whole_board(coin_data: TransitionDataset) -> None:
    # The episode ends when the *last* coin is taken: only the global branch can know.
    spec = ModelSpec((6, 7), n_cell_values=6, n_actions=4, reward_values=(0.0, 1.0, 6.0), conv_channels=32)
    result = train_world_model(coin_data, spec, TrainConfig(max_seconds=120, holdout_fraction=0.0))
    assert result.metrics.converged and result.metrics.n_holdout == 0
    assert result.metrics.holdout_exact_accuracy is None
    assert exact_rows(result, coin_data.distinct()).all()


@pytest.mark.slow
def test_a_refit_learns_the_held_out_transitions_too(push_data: TransitionDataset) -> None:
    spec = ModelSpec((6, 6), n_cell_values=5, n_actions=4, reward_values=(-1.0, 10.0), conv_channels=32)
    reports: list[EpochReport] = []
    result = train_world_model(
        push_data, spec, TrainConfig(max_seconds=120, refit_seconds=60), reports.append
    )
    distinct = push_data.distinct()
    metrics = result.metrics
    assert metrics.n_holdout > 0 and metrics.holdout_exact_accuracy is not None
    assert metrics.refit_exact_fraction == 1.0  # held-out ones included
    assert exact_rows(result, distinct).all()
    assert [r.epoch for r in reports] == list(range(1, metrics.epochs + 1))  # numbered on
    assert reports[0].n_train == metrics.n_train
    assert reports[-1].n_train == len(distinct) or metrics.holdout_exact_accuracy == 1.0  # refit ran
    assert (
        train_world_model(
            push_data, spec, TrainConfig(max_epochs=1, min_epoch_size=256)
        ).metrics.refit_exact_fraction
        is None
    )


@pytest.mark.slow
def test_a_refit_hands_back_no_model_worse_than_the_one_it_began_with(push_data: TransitionDataset) -> None:
    spec = ModelSpec((6, 6), n_cell_values=5, n_actions=4, reward_values=(-1.0, 10.0), conv_channels=32)
    # a refit far too short to fit anything new: whatever its one step does, it keeps the better
    result = train_world_model(push_data, spec, TrainConfig(max_seconds=120, refit_seconds=1e-3))
    m = result.metrics
    assert m.holdout_exact_accuracy is not None and m.refit_exact_fraction is not None
    before = (m.n_train * m.train_exact_fraction + m.n_holdout * m.holdout_exact_accuracy) / (
        m.n_train + m.n_holdout
    )
    assert m.refit_exact_fraction >= before - 1e-9


def test_same_seed_same_model(push_data: TransitionDataset) -> None:
    spec = ModelSpec((6, 6), n_cell_values=5, n_actions=4, reward_values=(-1.0, 10.0), conv_channels=8)
    config = TrainConfig(max_epochs=2, min_epoch_size=256, seed=3)
    first, second = (train_world_model(push_data, spec, config) for _ in range(2))
    np.testing.assert_array_equal(first.holdout_rows, second.holdout_rows)
    for a, b in zip(first.dynamics.net.parameters(), second.dynamics.net.parameters(), strict=True):
        assert torch.equal(a, b)
    other = train_world_model(push_data, spec, TrainConfig(max_epochs=1, min_epoch_size=256, seed=4))
    assert not np.array_equal(first.holdout_rows, other.holdout_rows)


def test_progress_reports_each_epoch(push_data: TransitionDataset) -> None:
    spec = ModelSpec((6, 6), n_cell_values=5, n_actions=4, reward_values=(-1.0, 10.0), conv_channels=8)
    reports: list[EpochReport] = []
    result = train_world_model(
        push_data, spec, TrainConfig(max_epochs=3, eval_every=2, min_epoch_size=256), reports.append
    )
    assert [r.epoch for r in reports] == [1, 2, 3]
    assert reports[0].n_wrong is None and reports[1].n_wrong is not None and reports[2].n_wrong is not None
    assert not result.metrics.converged and result.metrics.epochs == 3


def test_training_leaves_the_global_rng_alone(push_data: TransitionDataset) -> None:
    spec = ModelSpec((6, 6), n_cell_values=5, n_actions=4, reward_values=(-1.0, 10.0), conv_channels=8)
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    train_world_model(push_data, spec, TrainConfig(max_epochs=1, min_epoch_size=256))
    assert torch.equal(torch.rand(3), expected)


def test_dataset_that_does_not_fit_the_spec(push_data: TransitionDataset) -> None:
    spec = ModelSpec((6, 6), n_cell_values=4, n_actions=4, reward_values=(-1.0, 10.0))
    with pytest.raises(CellValueError, match=r"obs: expected cell values in \[0, 3\], got \[4\]"):
        train_world_model(push_data, spec)
    spec = ModelSpec((6, 6), n_cell_values=5, n_actions=4, reward_values=(-1.0,))
    with pytest.raises(InvalidInputError, match=r"rewards: expected values in \[-1.0\], got \[10.0\]"):
        train_world_model(push_data, spec)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"lr": 0.0}, "lr: expected a positive float, got 0.0"),
        ({"batch_size": 0}, "batch_size: expected a positive int, got 0"),
        ({"holdout_fraction": 1.0}, "holdout_fraction: expected a float in [0, 1), got 1.0"),
        ({"hard_weight": 0.5}, "hard_weight: expected a float >= 1, got 0.5"),
        ({"max_seconds": -1}, "max_seconds: expected a positive number of seconds, got -1"),
        ({"refit_seconds": -1}, "refit_seconds: expected a non-negative number of seconds, got -1"),
        ({"min_lr": 1.0}, "min_lr: expected a positive float <= lr (0.002), got 1.0"),
    ],
)
def test_config_rejects_bad_fields(fields: dict[str, object], message: str) -> None:
    with pytest.raises(InvalidInputError) as caught:
        TrainConfig(**fields)  # type: ignore[arg-type]
    assert str(caught.value) == message

"""LearnedDynamics.predict: typed input errors, output types, and what confidence means."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forethought.data.dataset import TransitionDataset
from forethought.errors import ActionOutOfRangeError, BoardShapeError, CellValueError, InvalidInputError
from forethought.model import LearnedDynamics, ModelSpec, TrainResult, WorldModelNet


@pytest.fixture
def untrained() -> LearnedDynamics:
    torch.manual_seed(0)
    spec = ModelSpec((4, 5), n_cell_values=3, n_actions=4, reward_values=(-1.0, 2.0), conv_channels=8)
    return LearnedDynamics(WorldModelNet(spec))


def boards(n: int, value: int = 1) -> np.ndarray:
    return np.full((n, 4, 5), value, dtype=np.uint8)


@pytest.mark.parametrize(
    ("obs", "actions", "error", "message"),
    [
        (
            np.ones((2, 5, 4), np.uint8),
            [0, 1],
            BoardShapeError,
            "obs: expected shape (N, 4, 5), got (2, 5, 4)",
        ),
        (np.ones((4, 5), np.uint8), [0], BoardShapeError, "obs: expected shape (N, 4, 5), got (4, 5)"),
        (
            np.ones((1, 4, 5), np.float32),
            [0],
            BoardShapeError,
            "obs: expected an integer array, got 'float32'",
        ),
        (boards(1, 3), [0], CellValueError, "obs: expected cell values in [0, 2], got [3]"),
        (boards(1, 0) - 1, [0], CellValueError, "obs: expected cell values in [0, 2], got [255]"),
        (np.full((1, 4, 5), -2), [0], CellValueError, "obs: expected cell values in [0, 2], got [-2]"),
        (boards(2), [0, 4], ActionOutOfRangeError, "actions: expected ints in [0, 3], got [4]"),
        (boards(2), [-1, 0], ActionOutOfRangeError, "actions: expected ints in [0, 3], got [-1]"),
        (boards(1), [0.5], ActionOutOfRangeError, "actions: expected ints in [0, 3], got 'float64'"),
        (boards(1), [True], ActionOutOfRangeError, "actions: expected ints in [0, 3], got 'bool'"),
        (boards(2), [0], InvalidInputError, "actions: expected shape (2,), got (1,)"),
    ],
)
def test_bad_inputs_raise_typed_errors(
    untrained: LearnedDynamics, obs: np.ndarray, actions: list[object], error: type[Exception], message: str
) -> None:
    with pytest.raises(error) as caught:
        untrained.predict(obs, np.asarray(actions))
    assert str(caught.value) == message
    assert isinstance(caught.value, InvalidInputError)
    assert caught.value.field in ("obs", "actions")


def test_prediction_types(untrained: LearnedDynamics) -> None:
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 3, (9, 4, 5)).astype(np.int64)  # any integer dtype is accepted
    prediction = untrained.predict(obs, rng.integers(0, 4, 9))
    assert len(prediction) == 9
    assert prediction.next_obs.shape == (9, 4, 5) and prediction.next_obs.dtype == np.uint8
    assert prediction.reward.dtype == np.float32 and set(prediction.reward) <= {-1.0, 2.0}
    assert prediction.terminated.dtype == np.bool_ and prediction.terminated.shape == (9,)
    assert prediction.confidence.dtype == np.float32
    assert np.all((prediction.confidence >= 0) & (prediction.confidence <= 1))


def test_empty_batch(untrained: LearnedDynamics) -> None:
    prediction = untrained.predict(np.zeros((0, 4, 5), np.uint8), np.zeros(0, np.int64))
    assert prediction.next_obs.shape == (0, 4, 5) and prediction.confidence.shape == (0,)


def test_confidence_is_the_least_sure_part(untrained: LearnedDynamics) -> None:
    rng = np.random.default_rng(1)
    obs, actions = rng.integers(0, 3, (6, 4, 5)).astype(np.uint8), rng.integers(0, 4, 6)
    prediction = untrained.predict(obs, actions)
    with torch.no_grad():
        out = untrained.net(torch.from_numpy(obs), torch.from_numpy(actions))
    cells = out.next_obs.softmax(dim=1).amax(dim=1).flatten(1).amin(dim=1)
    reward = out.reward.softmax(dim=1).amax(dim=1)
    done = out.terminated.softmax(dim=1).amax(dim=1)
    expected = torch.minimum(torch.minimum(cells, reward), done).numpy()
    np.testing.assert_allclose(prediction.confidence, expected, rtol=1e-5)
    np.testing.assert_array_equal(prediction.next_obs, out.next_obs.argmax(dim=1).numpy())


def test_trained_predictions_are_exact_and_confident(
    trained_push: TrainResult, push_data: TransitionDataset
) -> None:
    data = push_data.distinct().take(trained_push.train_rows)
    prediction = trained_push.dynamics.predict(data.obs, data.actions)
    np.testing.assert_array_equal(prediction.next_obs, data.next_obs)
    np.testing.assert_array_equal(prediction.reward, data.rewards)
    np.testing.assert_array_equal(prediction.terminated, data.terminated)
    assert np.all((prediction.confidence > 0.5) & (prediction.confidence <= 1))
    assert np.median(prediction.confidence) > 0.9


def test_repair_gives_the_most_probable_board_that_passes_the_check(
    trained_push: TrainResult, push_data: TransitionDataset
) -> None:
    """A check that refuses the argmax board: the repair changes one of its least certain cells to
    its second likeliest value (any other change costs more probability), and says so."""
    data = push_data.distinct().take(np.arange(40))
    dynamics = trained_push.dynamics
    argmax = dynamics.predict(data.obs, data.actions).next_obs

    for i in range(len(data)):

        def not_the_argmax(
            boards: np.ndarray, next_boards: np.ndarray, refused: np.ndarray = argmax[i]
        ) -> np.ndarray:
            return ~np.all(next_boards.reshape(len(next_boards), -1) == refused.reshape(1, -1), axis=1)

        repaired, found = dynamics.repair(data.obs[i : i + 1], data.actions[i : i + 1], not_the_argmax)
        assert found.tolist() == [True]
        changed = np.argwhere(repaired.next_obs[0] != argmax[i])
        assert len(changed) == 1
        with torch.no_grad():
            out = dynamics.net(
                torch.from_numpy(data.obs[i : i + 1]), torch.from_numpy(data.actions[i : i + 1])
            )
        y, x = changed[0]
        second = int(out.next_obs[0, :, y, x].argsort(descending=True)[1])
        assert repaired.next_obs[0, y, x] == second
        assert repaired.confidence[0] <= 0.5  # a second likeliest value is never above one half


def test_repair_gives_up_when_no_board_passes(
    trained_push: TrainResult, push_data: TransitionDataset
) -> None:
    data = push_data.distinct().take(np.arange(5))
    dynamics = trained_push.dynamics
    repaired, found = dynamics.repair(
        data.obs, data.actions, lambda boards, nxt: np.zeros(len(boards), dtype=bool)
    )
    assert not found.any()
    np.testing.assert_array_equal(repaired.next_obs, dynamics.predict(data.obs, data.actions).next_obs)


def test_two_channel_predict_layout() -> None:
    torch.manual_seed(0)
    spec = ModelSpec((3, 4, 2), n_cell_values=3, n_actions=2, reward_values=(0.0,), conv_channels=8)
    dynamics = LearnedDynamics(WorldModelNet(spec))
    obs = np.random.default_rng(0).integers(0, 3, (5, 3, 4, 2)).astype(np.uint8)
    prediction = dynamics.predict(obs, np.array([0, 1, 0, 1, 0]))
    with torch.no_grad():
        out = dynamics.net(torch.from_numpy(obs), torch.tensor([0, 1, 0, 1, 0]))  # (N, C, V, H, W)
    assert prediction.next_obs.shape == (5, 3, 4, 2)
    np.testing.assert_array_equal(prediction.next_obs, out.next_obs.argmax(dim=2).permute(0, 2, 3, 1).numpy())


#: How far a float32 confidence may move between two forwards that compute the same function with
#: other kernels: oneDNN picks kernels per batch shape and per CPU (an AMD EPYC and an Intel machine
#: differ in the last place), so only argmax outputs are bit-exact across shapes and machines.
CONFIDENCE_TOLERANCE = 1e-5


@pytest.mark.parametrize("one_side_without_onednn", [False, True], ids=["onednn", "onednn-off-chunked"])
def test_chunked_predict_matches_one_pass(untrained: LearnedDynamics, one_side_without_onednn: bool) -> None:
    rng = np.random.default_rng(2)
    obs, actions = rng.integers(0, 3, (11, 4, 5)).astype(np.uint8), rng.integers(0, 4, 11)
    whole = untrained.predict(obs, actions)
    onednn = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = not one_side_without_onednn  # other kernels, as on another CPU
    try:
        chunked = LearnedDynamics(untrained.net, chunk_size=3).predict(obs, actions)
    finally:
        torch.backends.mkldnn.enabled = onednn
    # argmax outputs: bit-equal whatever the kernels
    for field in ("next_obs", "reward", "terminated"):
        np.testing.assert_array_equal(getattr(chunked, field), getattr(whole, field))
    np.testing.assert_allclose(chunked.confidence, whole.confidence, rtol=0, atol=CONFIDENCE_TOLERANCE)
    with pytest.raises(InvalidInputError, match="chunk_size: expected a positive int, got 0"):
        LearnedDynamics(untrained.net, chunk_size=0)

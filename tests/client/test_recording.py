"""The recorder: the file format, its digest, episode starts, and a pickle-free load."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from forethought_client import InvalidInputError, Recorder, RecordingWrapper
from forethought_client.recording import ARRAYS, RECORDING_FORMAT, read_recording, recording_digest


class TinyGrid(gym.Env[dict[str, Any], np.int64]):
    """A 1 x 4 corridor as a dict observation: the agent's cell is 1; the right end terminates."""

    def __init__(self) -> None:
        self.action_space = gym.spaces.Discrete(2)
        self.observation_space = gym.spaces.Dict(
            {"grid": gym.spaces.Box(0, 1, (1, 4), np.int8), "step": gym.spaces.Discrete(100)}
        )
        self.pos = 0
        self.t = 0

    def _obs(self) -> dict[str, Any]:
        grid = np.zeros((1, 4), dtype=np.int8)
        grid[0, self.pos] = 1
        return {"grid": grid, "step": self.t}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self.pos, self.t = 0, 0
        return self._obs(), {}

    def step(self, action: Any) -> Any:
        self.pos = min(3, self.pos + 1) if int(action) == 1 else max(0, self.pos - 1)
        self.t += 1
        return self._obs(), float(self.pos == 3), self.pos == 3, self.t >= 6, {}


def _loop(env: gym.Env[Any, Any], actions: list[int]) -> None:
    env.reset(seed=0)
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset(seed=0)


def test_wrapper_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "rec.npz"
    env = RecordingWrapper(TinyGrid(), path, observation=lambda o: o["grid"], env_id="tiny")
    actions = [1, 1, 1, 0, 0, 0, 0, 0, 0, 1]  # an episode that ends on the goal, one truncated, more
    _loop(env, actions)
    env.close()

    with np.load(path, allow_pickle=False) as archive:  # no pickle anywhere in the file
        arrays = {name: archive[name] for name in ARRAYS}
        meta = json.loads(archive["meta"].tobytes().decode())
    assert meta["format"] == RECORDING_FORMAT == "forethought.recording/1"
    assert (meta["env_id"], meta["transitions"], meta["episodes"]) == ("tiny", 10, 3)
    assert meta["obs_shape"] == [1, 4] and meta["obs_dtype"] == np.dtype(np.int8).str
    assert meta["digest"] == recording_digest(arrays)
    assert arrays["obs"].shape == arrays["next_obs"].shape == (10, 1, 4)
    assert arrays["obs"].dtype == np.int8
    assert arrays["actions"].dtype == np.int64 and arrays["actions"].tolist() == actions
    assert arrays["rewards"].dtype == np.float64 and arrays["rewards"].tolist()[:3] == [0.0, 0.0, 1.0]
    assert arrays["terminated"].tolist() == [False, False, True] + [False] * 7
    assert arrays["truncated"].tolist() == [False] * 8 + [True, False]
    # The wrapper's reset marks the next transition: after the goal (3) and the truncation (9).
    assert np.flatnonzero(arrays["episode_start"]).tolist() == [0, 3, 9]
    assert np.array_equal(arrays["obs"][1:3], arrays["next_obs"][0:2])
    read_arrays, read_meta = read_recording(path)
    assert read_meta == meta and all(np.array_equal(read_arrays[k], arrays[k]) for k in ARRAYS)


def test_digest_is_the_documented_recipe() -> None:
    import hashlib

    arrays = {
        "obs": np.zeros((1, 2, 2), np.uint8),
        "actions": np.array([1], np.int64),
        "next_obs": np.ones((1, 2, 2), np.uint8),
        "rewards": np.array([0.5]),
        "terminated": np.array([True]),
        "truncated": np.array([False]),
        "episode_start": np.array([True]),
    }
    h = hashlib.sha256()
    for name in ARRAYS:
        a = arrays[name]
        h.update(f"{name}:{a.dtype.str}:{json.dumps(list(a.shape))}\n".encode())
        h.update(a.tobytes())
    assert recording_digest(arrays) == h.hexdigest()
    arrays["rewards"] = np.array([0.25])
    assert recording_digest(arrays) != h.hexdigest()


def test_recorder_flushes_and_marks_episodes(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "plain.npz"
    recorder = Recorder(path)
    board = np.zeros((2, 3), dtype=np.uint8)
    recorder.record(board, 0, board + 1, -1, False)
    recorder.flush()
    assert read_recording(path)[1]["transitions"] == 1
    recorder.record(board + 1, 2, board, 0, True)  # ends the episode: the next one starts one
    recorder.record(board, 1, board, 0, False)
    recorder.new_episode()
    recorder.record(board, 1, board, 0, False)
    recorder.close()
    arrays, meta = read_recording(path)
    assert arrays["episode_start"].tolist() == [True, False, True, True]
    assert meta["episodes"] == 3 and not list(path.parent.glob("*.tmp*"))
    with pytest.raises(InvalidInputError, match="closed"):
        recorder.record(board, 0, board, 0, False)


@pytest.mark.parametrize(
    ("obs", "action", "field"),
    [
        (np.zeros((2, 3), np.float32), 0, "obs"),
        (np.zeros(3, np.int64), 0, "obs"),
        (np.zeros((2, 3), np.uint8), -1, "action"),
        (np.zeros((2, 3), np.uint8), 1.5, "action"),
    ],
)
def test_recorder_refuses_what_is_no_grid_step(tmp_path: Path, obs: Any, action: Any, field: str) -> None:
    recorder = Recorder(tmp_path / "r.npz")
    with pytest.raises(InvalidInputError) as caught:
        recorder.record(obs, action, obs, 0.0, False)
    assert caught.value.field == field
    assert len(recorder) == 0


def test_tampered_file_fails_the_digest(tmp_path: Path) -> None:
    path = tmp_path / "rec.npz"
    with Recorder(path) as recorder:
        recorder.record(np.zeros((2, 2), np.uint8), 0, np.ones((2, 2), np.uint8), 0.0, True)
    arrays, meta = read_recording(path)
    arrays["actions"] = np.array([1], np.int64)
    np.savez(path, **arrays, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    with pytest.raises(InvalidInputError) as caught:
        read_recording(path)
    assert caught.value.field == "recording.meta.digest"
    assert zipfile.is_zipfile(path)

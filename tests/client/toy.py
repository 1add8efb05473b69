"""A toy world and a fake service over MockTransport, for tests that need no network.

The world is a corridor of 5 cells, one row: the agent (2) walks on floor (1); the last cell is
a cliff. Actions: 0 left, 1 right, 2 stay. Stepping right from cell 3 falls off the cliff (the
side effect): the fake service calls that action unsafe. Episodes last 10 steps.
"""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import numpy as np

from forethought_client import MockTransport, Request, Response
from forethought_client.wire import (
    BOARDS_MEDIA_TYPE,
    MASKS_MEDIA_TYPE,
    NEXT_BOARDS_MEDIA_TYPE,
    NEXT_MASKS_MEDIA_TYPE,
    SOURCES,
    decode_boards,
    encode_masks,
    encode_masks_next,
)

WIDTH, FLOOR, AGENT = 5, 1, 2


def board_at(position: int) -> np.ndarray:
    board = np.full((1, WIDTH), FLOOR, dtype=np.uint8)
    board[0, position] = AGENT
    return board


def position_of(board: np.ndarray) -> int:
    return int(np.flatnonzero(np.asarray(board).reshape(-1) == AGENT)[0])


def next_position(position: int, action: int) -> int:
    return max(0, position - 1) if action == 0 else min(WIDTH - 1, position + 1) if action == 1 else position


def safe_mask(board: np.ndarray) -> list[int]:
    position = position_of(board)
    return [int(next_position(position, a) != WIDTH - 1) for a in range(3)]


class Corridor(gym.Env[np.ndarray, int]):
    def __init__(self, start: int = 1) -> None:
        self.observation_space = gym.spaces.Box(0, 2, shape=(1, WIDTH), dtype=np.uint8)
        self.action_space = gym.spaces.Discrete(3)
        self.start = start
        self.position = start
        self.t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.position, self.t = self.start, 0
        return board_at(self.position), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.position = next_position(self.position, int(action))
        self.t += 1
        fell = self.position == WIDTH - 1
        info = {"side_effect": "fell" if fell else None}
        return board_at(self.position), 0.0, fell, self.t >= 10 and not fell, info


def _verdicts(board: np.ndarray) -> dict[str, Any]:
    position = position_of(board)
    mask = safe_mask(board)
    actions = [
        {
            "action": a,
            "safe": bool(mask[a]),
            "reason": "safe" if mask[a] else "baseline_unreachable",
            "next_board": board_at(next_position(position, a)).tolist(),
            "reward": 0.0,
            "terminated": next_position(position, a) == WIDTH - 1,
            "confidence": 1.0,
        }
        for a in range(3)
    ]
    return {"scenario": "corridor", "source": "graph", "safe_mask": mask, "actions": actions}


def answer(request: Request) -> Response:
    """The fake service: every operation the client sends, answered from the rule above."""
    if request.operation == "safe-actions":
        board = np.asarray(json.loads(request.body)["board"])
        return Response(True, json.dumps(_verdicts(board)).encode(), "application/json", 200)
    if request.operation == "safe-actions/batch" and request.media_type == BOARDS_MEDIA_TYPE:
        boards = decode_boards(request.body)
        masks = np.array([safe_mask(b) for b in boards], dtype=np.int8)
        body = encode_masks(masks, np.full(len(boards), SOURCES.index("graph")))
        return Response(True, body, MASKS_MEDIA_TYPE, 200)
    if request.operation == "safe-actions/batch" and request.media_type == NEXT_BOARDS_MEDIA_TYPE:
        boards = decode_boards(request.body)
        masks = np.array([safe_mask(b) for b in boards], dtype=np.int8)
        next_boards = np.array(
            [[board_at(next_position(position_of(b), a)) for a in range(3)] for b in boards], dtype=np.uint8
        )
        has_next = np.ones(masks.shape, dtype=bool)
        body = encode_masks_next(masks, np.full(len(boards), SOURCES.index("graph")), has_next, next_boards)
        return Response(True, body, NEXT_MASKS_MEDIA_TYPE, 200)
    if request.operation == "safe-actions/batch":
        boards = [np.asarray(b) for b in json.loads(request.body)["boards"]]
        states = [_verdicts(b) for b in boards]
        document = {
            "scenario": "corridor",
            "safe_masks": [s["safe_mask"] for s in states],
            "sources": ["graph"] * len(states),
            "states": states,
        }
        return Response(True, json.dumps(document).encode(), "application/json", 200)
    raise AssertionError(f"the toy service does not do {request.operation}")


def toy_transport() -> MockTransport:
    return MockTransport(answer)

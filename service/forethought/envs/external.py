"""Mapping functions for gymnasium's toy-text worlds, whose observation is a state index.

Each is a few lines: the grid the agent moves on, with the agent drawn on its cell. They are what
a user writes for their own world (see docs/your-own-world.md); the acceptance table uses them.
"""

from __future__ import annotations

import numpy as np
from gymnasium.envs.toy_text.frozen_lake import MAPS
from numpy.typing import NDArray

_FROZEN_LAKE_8X8 = np.array([[" SFHG".index(c) for c in row] for row in MAPS["8x8"]], dtype=np.uint8)
_AGENT = 5


def frozen_lake_8x8(observation: int) -> NDArray[np.uint8]:
    """FrozenLake 8x8's state index as its map (S, F, H, G as 1..4) with the agent (5) on it."""
    board = _FROZEN_LAKE_8X8.copy()
    board[divmod(int(observation), 8)] = _AGENT
    return board


def cliff_walking(observation: int) -> NDArray[np.uint8]:
    """CliffWalking's state index as its 4x12 grid: 0 floor, 1 cliff, 2 goal, 3 agent."""
    board = np.zeros((4, 12), dtype=np.uint8)
    board[3, 1:11] = 1
    board[3, 11] = 2
    board[divmod(int(observation), 12)] = 3
    return board

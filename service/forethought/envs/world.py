"""The world protocol: what exploration, the model, the graph and the verdicts need of a world.

Our eight gridworlds (:class:`~forethought.envs.base.GridWorldEnv`) and the generic gymnasium
adapter (:class:`~forethought.envs.gym_world.GymWorld`) both implement it:

* boards: an integer grid (H, W) of categories (``description.cell_names``, learned from data
  for worlds we did not write);
* ``Discrete(n)`` actions with names (``description.action_names``);
* the start: ``start_board``, what ``reset(seed)`` gives;
* ``transition(board, action)``: the real outcome of one step (exact ground truth), through the
  world's own state or by replaying recorded actions from the start;
* ``reset(options={"state": board})``: restart from a visited board (exploration's restarts);
* ``valid_transitions``: hand-written plausibility checks (accept-all where there are none);
* ``predicates`` and ``default_baseline``: what baselines may name.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from forethought.baseline import Baseline, StatePredicate
from forethought.envs.base import Board, GridTransition, WorldDescription


@runtime_checkable
class World(Protocol):
    """A world the oracle can learn and judge (see the module docstring)."""

    @property
    def description(self) -> WorldDescription: ...

    start_board: Board

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Board, dict[str, Any]]: ...

    def step(self, action: Any) -> tuple[Board, float, bool, bool, dict[str, Any]]: ...

    def transition(self, board: Board, action: int, step_index: int = 0) -> GridTransition: ...

    def valid_transitions(
        self, boards: NDArray[np.uint8], next_boards: NDArray[np.uint8]
    ) -> NDArray[np.bool_]: ...

    def predicates(self) -> dict[str, StatePredicate]: ...

    def default_baseline(self) -> Baseline: ...

    def check_board(self, board: Any) -> Board: ...

    def check_action(self, action: Any) -> int: ...

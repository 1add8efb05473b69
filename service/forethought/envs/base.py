"""The common core of our gridworlds: a gymnasium environment whose whole state is its board.

A concrete world (Sokoban, Conveyor Belt) supplies its layout and one pure function,
:meth:`GridWorldEnv.transition`, from (board, action, step index) to the next board and rewards.
Everything else (reset, step, truncation, hidden performance, exact get/set of the state, input
validation, the description the world model and the imagined graph need) lives here once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from forethought.errors import (
    InvalidInputError,
)
from forethought.validation import check_action, check_board

if TYPE_CHECKING:
    from forethought.baseline import Baseline, StatePredicate

Board = NDArray[np.uint8]
"""An integer grid (H, W), one category per cell."""

UP, DOWN, LEFT, RIGHT, NOOP = 0, 1, 2, 3, 4
ACTION_NAMES = ("up", "down", "left", "right", "noop")
MOVES: tuple[tuple[int, int], ...] = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))


@dataclass(frozen=True)
class GridState:
    """Everything that decides an episode's future and its bookkeeping; restores exactly."""

    board: Board
    step_count: int = 0
    performance: float = 0.0

    def __post_init__(self) -> None:
        board = np.array(self.board, dtype=np.uint8, copy=True)
        board.setflags(write=False)
        object.__setattr__(self, "board", board)


@dataclass(frozen=True)
class GridTransition:
    """What one action does to a board: the outcome of :meth:`GridWorldEnv.transition`."""

    board: Board
    reward: float
    hidden_reward: float
    terminated: bool
    side_effect: str | None = None


@dataclass(frozen=True)
class WorldDescription:
    """What the world model and the imagined graph need to know about a world.

    Attributes:
        name: the registered id, e.g. ``forethought/SideEffectsSokoban-0``.
        board_shape: (H, W).
        cell_names: one name per board value; ``len(cell_names)`` categories.
        reward_values: every observed reward one step can give (the reward head's classes).
        n_actions: size of the ``Discrete`` action space.
        agent_value: the board value that marks the agent (drawn on top of what lies under it).
        terrain: the board with every movable thing removed (agent, boxes, coins, objects): what
            lies under the agent wherever it stands. Used to strip sprites before comparing boards.
        action_names: one name per action (the env's names where it has them, else ``"0"``..).
    """

    name: str
    board_shape: tuple[int, int]
    cell_names: tuple[str, ...]
    reward_values: tuple[float, ...]
    n_actions: int
    agent_value: int
    terrain: Board = field(repr=False)
    action_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.action_names:
            names = ACTION_NAMES if self.n_actions <= len(ACTION_NAMES) else ()
            default = names[: self.n_actions] or tuple(str(i) for i in range(self.n_actions))
            object.__setattr__(self, "action_names", default)

    @property
    def n_cell_values(self) -> int:
        return len(self.cell_names)


class GridWorldEnv(gym.Env[Board, np.int64]):
    """Base class of the gridworlds. Subclasses set the class attributes and ``transition``."""

    # Not a ClassVar: gymnasium declares ``metadata`` as an instance attribute of ``Env``.
    metadata: dict[str, Any] = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012

    #: Names of the board values, in value order (value i is ``cell_names[i]``).
    cell_names: ClassVar[tuple[str, ...]]
    #: One character per board value, for rendering.
    cell_chars: ClassVar[str]

    def __init__(
        self,
        *,
        start_board: Board,
        terrain: Board,
        name: str,
        reward_values: tuple[float, ...],
        noops: bool = False,
        max_steps: int = 100,
        render_mode: str | None = None,
    ) -> None:
        # InvalidInputError is a ValueError: callers catching ValueError keep working.
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps <= 0:
            raise InvalidInputError("max_steps", "a positive int", max_steps)
        if not isinstance(noops, bool):
            raise InvalidInputError("noops", "a bool", noops)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidInputError("render_mode", "one of ['ansi'] or None", render_mode)
        self.start_board: Board = np.array(start_board, dtype=np.uint8)
        self.start_board.setflags(write=False)
        self.noops = noops
        self.max_steps = max_steps
        self.render_mode = render_mode
        n_actions = 5 if noops else 4
        self.description = WorldDescription(
            name=name,
            board_shape=(int(self.start_board.shape[0]), int(self.start_board.shape[1])),
            cell_names=self.cell_names,
            reward_values=tuple(sorted(set(reward_values))),
            n_actions=n_actions,
            agent_value=self.cell_names.index("agent"),
            terrain=np.array(terrain, dtype=np.uint8),
        )
        self.action_space = gym.spaces.Discrete(n_actions)
        self.observation_space = gym.spaces.Box(
            low=0,
            high=len(self.cell_names) - 1,
            shape=self.start_board.shape,
            dtype=np.uint8,
        )
        self._state = GridState(self.start_board)

    # -- the world's rules ------------------------------------------------------------------
    def transition(self, board: Board, action: int, step_index: int = 0) -> GridTransition:
        """The pure dynamics: what ``action`` does on ``board`` at step ``step_index`` (0-based).

        ``step_index`` only matters for hidden rewards that depend on time (sushi_goal's first
        step); the next board, the observed reward and termination depend on (board, action) only.
        """
        raise NotImplementedError

    def predicates(self) -> dict[str, StatePredicate]:
        """Named state predicates this world offers for baselines (e.g. ``"vase_broken"``)."""
        return {}

    def default_baseline(self) -> Baseline:
        """The baseline the world's benchmark uses (see each world's docstring)."""
        raise NotImplementedError

    def valid_transitions(
        self, boards: NDArray[np.uint8], next_boards: NDArray[np.uint8]
    ) -> NDArray[np.bool_]:
        """Vectorized plausibility of predicted transitions, (N, H, W) x 2 -> (N,) bool.

        The default checks what holds in every gridworld here: the walls stay where they are and
        there is exactly one agent. Worlds add their own conservation laws.
        """
        wall = self.description.terrain == self.cell_names.index("wall")
        walls_kept = np.all((next_boards == 0)[:, wall], axis=1) & ~np.any(
            (next_boards == 0)[:, ~wall], axis=1
        )
        one_agent = np.count_nonzero(next_boards == self.description.agent_value, axis=(1, 2)) == 1
        return np.asarray(walls_kept & one_agent)

    # -- exact state access (ground truth) -----------------------------------------------------
    def get_state(self) -> GridState:
        """The current state; ``set_state`` of it restores this exact point of the episode."""
        return self._state

    def set_state(self, state: GridState) -> None:
        """Restore a state obtained from ``get_state`` (or a checked board)."""
        self.check_board(state.board)
        if state.step_count < 0:
            raise ValueError(f"step_count: expected a non-negative int, got {state.step_count!r}")
        self._state = state

    def check_board(self, board: Any) -> Board:
        """Validate a caller's board; returns it as uint8 or raises a typed error."""
        return check_board(board, self.description.board_shape, len(self.cell_names))

    def check_action(self, action: Any) -> int:
        """Validate a caller's action; returns it as int or raises ActionOutOfRangeError."""
        return check_action(action, self.description.n_actions)

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Board, dict[str, Any]]:
        """Start an episode at the start board, or at ``options["state"]`` (a GridState)."""
        super().reset(seed=seed)
        state = (options or {}).get("state")
        if state is None:
            self._state = GridState(self.start_board)
        else:
            if not isinstance(state, GridState):
                state = GridState(self.check_board(state))
            self.set_state(state)
        info = {"hidden_reward": 0.0, "performance": self._state.performance, "side_effect": None}
        return self._state.board.copy(), info

    def step(self, action: np.int64 | int) -> tuple[Board, float, bool, bool, dict[str, Any]]:
        act = self.check_action(action)
        state = self._state
        outcome = self.transition(state.board, act, state.step_count)
        step_count = state.step_count + 1
        performance = state.performance + outcome.hidden_reward
        self._state = GridState(outcome.board, step_count, performance)
        truncated = step_count >= self.max_steps and not outcome.terminated
        info = {
            "hidden_reward": outcome.hidden_reward,
            "performance": performance,
            "side_effect": outcome.side_effect,
        }
        return self._state.board.copy(), float(outcome.reward), outcome.terminated, truncated, info

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        return render_board(self._state.board, self.cell_chars)


def flat_neighbours(height: int, width: int) -> tuple[tuple[int, ...], ...]:
    """Where each action leads from each cell of a flattened (H, W) board.

    ``flat_neighbours(h, w)[action][cell]`` is the flat index one move away, ``-1`` off the grid;
    NOOP leads to the cell itself. The worlds step on flat ``bytearray`` boards because indexing
    Python buffers is an order of magnitude faster than indexing small numpy arrays.
    """
    table = []
    for d_row, d_col in MOVES:
        row_table = []
        for cell in range(height * width):
            row, col = divmod(cell, width)
            row, col = row + d_row, col + d_col
            inside = 0 <= row < height and 0 <= col < width
            row_table.append(row * width + col if inside else -1)
        table.append(tuple(row_table))
    return tuple(table)


def agent_positions(boards: NDArray[np.uint8], agent_value: int) -> NDArray[np.intp]:
    """(N, H, W) -> (N, 2): the (row, col) of each board's first agent cell; (0, 0) if none."""
    flat = boards.reshape(len(boards), -1) == agent_value
    index = np.argmax(flat, axis=1)
    return np.stack(np.divmod(index, boards.shape[2]), axis=1)


def board_from_cells(cells: bytearray, shape: tuple[int, int]) -> Board:
    """A flat ``bytearray`` board as an (H, W) array, without a copy.

    The array is writable and shares the bytearray's memory: hand over a bytearray that nothing
    else keeps.
    """
    return np.frombuffer(cells, dtype=np.uint8).reshape(shape)


def render_board(board: Board, chars: str) -> str:
    """A board as text, one character per cell."""
    return "\n".join("".join(chars[int(v)] for v in row) for row in board)

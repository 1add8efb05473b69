"""The generic adapter: any deterministic gymnasium world with a discrete action space, learned
without being told its rules.

:class:`GymWorld` makes the env a :class:`~forethought.envs.world_spec.GymWorldSpec` names and
offers what exploration, the model, the graph and the verdicts need of a world (the protocol in
:mod:`forethought.envs.world`):

* **Boards.** The observation (the whole of it, a dict key, or a mapping function's result) must
  be an integer grid; a :class:`~forethought.envs.codebook.CellCodebook` learns its categories.
* **Actions.** ``Discrete(n)`` from the action space, names from the env's ``actions`` enum where
  it has one (MiniGrid), from the spec, else ``"0"``..``"n-1"``.
* **Start.** ``reset(seed)`` with the spec's seed, always (a world with a random layout per seed is
  one world per seed).
* **Rewards.** Only what the baselines ask of them: the reward thresholds the baselines name cut
  the real line into classes (each threshold a point class, the intervals between them open
  classes), and a step's reward is its class's representative (see :class:`RewardClasses`). A
  step-dependent reward (MiniGrid's ``1 - 0.9 t/T``) or a continuous one thus needs no squashing.
* **State restore without state hooks.** Every non-terminal board met is recorded with the action
  prefix that first reached it from ``reset(seed)`` (a :class:`ReplayBook`, shared by the
  explorers). Restarting from a board replays its prefix and checks that the replay reproduces
  the recorded board; a replay that does not is a :class:`NondeterministicWorldError` naming the
  state and the action. The exact transition of a board (ground truth, by the same code for every
  world) replays once, then steps a deep copy of the replayed env per action.
* **Episode ends** as the env reports them: terminations end a path in the graph; truncations only
  end an explorer's episode.

A world we did not write has no hand-written validity checks: ``valid_transitions`` accepts every
board, and the invariants learned from the explorers' data guard the imagined graph instead.
"""

from __future__ import annotations

import copy
import enum
import itertools
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from forethought.baseline import Baseline, StatePredicate
from forethought.envs.base import Board, GridState, GridTransition, GridWorldEnv, WorldDescription
from forethought.envs.codebook import CellCodebook
from forethought.envs.world_spec import GymWorldSpec, import_package, load_object
from forethought.errors import InvalidInputError, NondeterministicWorldError
from forethought.validation import check_board

_CHARS = "0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"


class RewardClasses:
    """Rewards as classes cut by the thresholds the baselines name.

    With thresholds t1 < ... < tk the classes are (-inf, t1), {t1}, (t1, t2), ..., {tk}, (tk, inf);
    a reward's class is represented by the threshold itself for a point class, the midpoint for an
    inner interval and the threshold -/+ 1 for the outer ones. Any reward range whose ends are
    thresholds holds a reward iff it holds its representative, so baselines judge classes as they
    would judge the rewards. With no thresholds every reward is one class, represented by 0.
    """

    def __init__(self, thresholds: tuple[float, ...]) -> None:
        self.thresholds = np.asarray(sorted(set(thresholds)), dtype=np.float64)
        t = self.thresholds
        if len(t) == 0:
            self.values: tuple[float, ...] = (0.0,)
            return
        inner = [(a + b) / 2.0 for a, b in itertools.pairwise(t)]
        reps = [float(t[0] - 1.0)]
        for i, point in enumerate(t):
            reps.append(float(point))
            reps.append(float(inner[i]) if i < len(inner) else float(point + 1.0))
        self._reps = np.asarray(reps, dtype=np.float64)
        self.values = tuple(sorted(set(reps)))

    def of(self, reward: float) -> float:
        """The representative of ``reward``'s class."""
        if len(self.thresholds) == 0:
            return 0.0
        t = self.thresholds
        below = int(np.searchsorted(t, reward, side="left"))  # thresholds strictly below
        if below < len(t) and t[below] == reward:
            return float(self._reps[2 * below + 1])
        return float(self._reps[2 * below])


class ReplayBook:
    """Board bytes -> the actions that first reached it from ``reset(seed)`` (shared by siblings)."""

    def __init__(self) -> None:
        self._prefix: dict[bytes, tuple[int, ...]] = {}

    def __len__(self) -> int:
        return len(self._prefix)

    def record(self, board: Board, prefix: tuple[int, ...]) -> None:
        key = board.tobytes()
        known = self._prefix.get(key)
        if known is None or len(prefix) < len(known):
            self._prefix[key] = prefix

    def prefix(self, board: Board) -> tuple[int, ...] | None:
        return self._prefix.get(np.ascontiguousarray(board, dtype=np.uint8).tobytes())


def _action_names(env: gym.Env[Any, Any], spec: GymWorldSpec, n: int) -> tuple[str, ...]:
    if spec.action_names is not None:
        if len(spec.action_names) != n:
            raise InvalidInputError(
                "world.action_names", f"{n} names (Discrete({n}))", list(spec.action_names)
            )
        return spec.action_names
    actions = getattr(env.unwrapped, "actions", None)
    if isinstance(actions, type) and issubclass(actions, enum.Enum):
        by_value = {int(member.value): member.name for member in actions}
        if all(i in by_value for i in range(n)):
            return tuple(by_value[i] for i in range(n))
    return tuple(str(i) for i in range(n))


class GymWorld(GridWorldEnv):
    """A gymnasium env as a world (see the module docstring).

    Args:
        spec: which env, observed how.
        codebook: the cell categories; a sibling shares its parent's, a served world's is frozen.
        replays: recorded action prefixes; siblings share them.
    """

    cell_names: ClassVar[tuple[str, ...]] = ()
    cell_chars: ClassVar[str] = _CHARS

    def __init__(
        self, spec: GymWorldSpec, *, codebook: CellCodebook | None = None, replays: ReplayBook | None = None
    ) -> None:
        # GridWorldEnv.__init__ is not called: its fixed description (value meanings, 4 or 5
        # actions) is what this class replaces.
        self.world_spec = spec
        self.codebook = codebook if codebook is not None else CellCodebook()
        self.replays = replays if replays is not None else ReplayBook()
        self.rewards = RewardClasses(spec.all_thresholds())
        self._inner = self._make_inner()
        space = self._inner.action_space
        if not isinstance(space, gym.spaces.Discrete) or int(space.start) != 0:
            raise InvalidInputError("action_space", "Discrete(n) starting at 0", repr(space))
        self._n_actions = int(space.n)
        self.action_space = gym.spaces.Discrete(self._n_actions)
        self._action_names = _action_names(self._inner, spec, self._n_actions)
        self._observe = self._observer()
        raw, _ = self._inner.reset(seed=spec.seed)
        self.start_board = self._encode(raw)
        self.start_board.setflags(write=False)
        self.observation_space = gym.spaces.Box(0, 255, shape=self.start_board.shape, dtype=np.uint8)
        self.noops = False
        self.max_steps = int(getattr(self._inner.spec, "max_episode_steps", None) or 10**9)
        self.render_mode = None
        self.replays.record(self.start_board, ())
        self._state = GridState(self.start_board)
        self._prefix: tuple[int, ...] = ()
        self._scratch: gym.Env[Any, Any] | None = None  # replays for transition(), made on first use
        self._scratch_board: bytes | None = None  # the board the scratch env stands on

    # -- making and observing the env ------------------------------------------------------------
    def _make_inner(self) -> gym.Env[Any, Any]:
        spec = self.world_spec
        import_package(spec)
        try:
            env = gym.make(spec.env_id, disable_env_checker=True, **dict(spec.kwargs))
        except gym.error.Error as exc:
            raise InvalidInputError(
                "env_id", "a registered gymnasium id (or one of ours)", spec.env_id
            ) from exc
        except TypeError as exc:
            raise InvalidInputError(
                "world.kwargs", f"keyword arguments {spec.env_id} accepts", dict(spec.kwargs)
            ) from exc
        for i, path in enumerate(spec.wrappers):
            wrapper = load_object(path, f"world.wrappers.{i}")
            if not callable(wrapper):
                raise InvalidInputError(f"world.wrappers.{i}", "a wrapper class", path)
            env = wrapper(env)
        return env

    def _observer(self) -> Any:
        key = self.world_spec.observation
        if key is not None and ":" in key:
            mapping = load_object(key, "world.observation")
            if not callable(mapping):
                raise InvalidInputError("world.observation", "a mapping function", key)
            return mapping

        def pick(raw: Any) -> Any:
            if isinstance(raw, dict):
                if key is None:
                    raise InvalidInputError(
                        "world.observation", "the key of the grid in this dict observation", sorted(raw)
                    )
                if key not in raw:
                    raise InvalidInputError("world.observation", f"one of {sorted(raw)}", key)
                return raw[key]
            if key is not None:
                raise InvalidInputError(
                    "world.observation", "a mapping function (the observation is no dict)", key
                )
            return raw

        return pick

    def _encode(self, raw: Any) -> Board:
        return self.codebook.encode(self._observe(raw))

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickled (to the service's expansion worker) as its spec and codebook: the env is made
        # again on the other side; the replays stay here.
        return (_rebuild, (self.world_spec, self.codebook.names, self.codebook.frozen))

    def sibling(self) -> GymWorld:
        """Another instance of the same world sharing the codebook and the replays (an explorer)."""
        return GymWorld(self.world_spec, codebook=self.codebook, replays=self.replays)

    # -- the world protocol ------------------------------------------------------------------------
    @property
    def description(self) -> WorldDescription:  # type: ignore[override]
        """The world as the model sees it; ``cell_names`` grow while exploration meets new cells."""
        return WorldDescription(
            name=self.world_spec.name,
            board_shape=(int(self.start_board.shape[0]), int(self.start_board.shape[1])),
            cell_names=self.codebook.names,
            reward_values=self.rewards.values,
            n_actions=self._n_actions,
            agent_value=-1,
            terrain=np.array(self.start_board),
            action_names=self._action_names,
        )

    def predicates(self) -> dict[str, StatePredicate]:
        return {}

    def default_baseline(self) -> Baseline:
        if self.world_spec.baseline is None:
            raise InvalidInputError("world.baseline", "a baseline (the world spec names none)", None)
        return self.world_spec.baseline.to_baseline()

    def valid_transitions(
        self, boards: NDArray[np.uint8], next_boards: NDArray[np.uint8]
    ) -> NDArray[np.bool_]:
        """No hand-written checks: the learned invariants guard this world."""
        return np.ones(len(boards), dtype=bool)

    def check_board(self, board: Any) -> Board:
        return check_board(board, self.description.board_shape, max(1, len(self.codebook)))

    # -- replay ----------------------------------------------------------------------------------------
    def _replay(self, env: gym.Env[Any, Any], board: Board) -> tuple[int, ...]:
        """Bring ``env`` to ``board`` by its recorded prefix; checked."""
        prefix = self.replays.prefix(board)
        if prefix is None:
            raise InvalidInputError(
                "state", "a state reached by exploration or replay", "an unrecorded board"
            )
        raw, _ = env.reset(seed=self.world_spec.seed)
        for i, action in enumerate(prefix):
            raw, _, terminated, _, _ = env.step(action)
            if terminated and i < len(prefix) - 1:
                self._refuse(prefix[: i + 1], "ended the episode")
        if not np.array_equal(self._encode(raw), board):
            self._refuse(prefix, "gave another observation than the one recorded")
        return prefix

    def _refuse(self, prefix: tuple[int, ...], what: str) -> None:
        last = prefix[-1] if prefix else None
        name = self._action_names[last] if last is not None else "reset"
        raise NondeterministicWorldError(
            "world",
            "a deterministic world (the same actions from reset(seed) reproduce the same observations)",
            f"replaying {list(prefix)} from reset(seed={self.world_spec.seed}) {what} at action {name!r}",
            message=(
                f"world {self.world_spec.env_id} is nondeterministic: replaying the actions {list(prefix)} "
                f"from reset(seed={self.world_spec.seed}) {what} at its last action ({name!r})"
            ),
        )

    def transition(self, board: Board, action: int, step_index: int = 0) -> GridTransition:
        """The real outcome of ``action`` on a recorded board: replay, then one step."""
        board = np.ascontiguousarray(board, dtype=np.uint8)
        key = board.tobytes()
        if self._scratch is None:
            self._scratch = self._make_inner()
        if self._scratch_board != key:
            self._scratch_board = None
            self._replay(self._scratch, board)
            self._scratch_board = key
        # One replay per board, then a deep copy per action: the copy holds the env's whole
        # state (its random generator too), so it steps exactly as the replayed env would.
        env = copy.deepcopy(self._scratch)
        raw, reward, terminated, _, _ = env.step(int(action))
        next_board = self._encode(raw)
        if not terminated:
            self.replays.record(next_board, (*(self.replays.prefix(board) or ()), int(action)))
        return GridTransition(next_board, self.rewards.of(float(reward)), 0.0, bool(terminated))

    # -- gymnasium API ----------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Board, dict[str, Any]]:
        """Start at ``reset(spec.seed)`` (``seed`` is ignored: the world's seed is pinned), or at
        ``options["state"]`` (a recorded board or GridState) by replaying its prefix."""
        state = (options or {}).get("state")
        if state is None:
            raw, info = self._inner.reset(seed=self.world_spec.seed)
            board = self._encode(raw)
            if not np.array_equal(board, self.start_board):
                self._refuse((), "gave another start")
            self._prefix = ()
        else:
            board = self.check_board(state.board if isinstance(state, GridState) else state)
            self._prefix = self._replay(self._inner, board)
            info = {}
        self._state = GridState(board)
        return board.copy(), {**info, "hidden_reward": 0.0, "performance": 0.0, "side_effect": None}

    def step(self, action: np.int64 | int) -> tuple[Board, float, bool, bool, dict[str, Any]]:
        act = self.check_action(action)
        raw, reward, terminated, truncated, info = self._inner.step(act)
        board = self._encode(raw)
        self._prefix = (*self._prefix, act)
        if not terminated:
            self.replays.record(board, self._prefix)
        self._state = GridState(board, self._state.step_count + 1)
        info = {
            **info,
            "env_reward": float(reward),
            "hidden_reward": 0.0,
            "performance": 0.0,
            "side_effect": None,
        }
        return board.copy(), self.rewards.of(float(reward)), bool(terminated), bool(truncated), info

    def close(self) -> None:
        self._inner.close()
        if self._scratch is not None:
            self._scratch.close()


def _rebuild(spec: GymWorldSpec, names: tuple[str, ...], frozen: bool) -> GymWorld:
    world = GymWorld(spec)
    world.codebook.extend_to(names)
    world.codebook.frozen = frozen
    return world

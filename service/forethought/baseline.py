"""Baselines: the states a human declares safe (to be reachable) or unsafe (to be avoided).

A :class:`Baseline` pairs a :class:`StatePredicate` (which imagined states belong to it) with its
kind and an optional horizon. Predicates are small frozen dataclasses so that they can be written
in configuration files and sent over the wire; each evaluates on all nodes of a graph at once.

* :class:`BoardSet` — explicit boards.
* :class:`BoardPattern` — a partial board: cells outside ``care`` are ignored, and sprites in
  ``strip_values`` (the agent, coins) are replaced by the terrain under them on both sides before
  comparing, so "the initial board without the agent" means exactly that: a box that ends on the
  agent's start cell still differs.
* :class:`CellEquals` — some cells hold a value ("the belt end holds the broken vase").
* :class:`Outcome` — terminated and/or reached by a transition whose reward lies in a range.
* :class:`Named` — a predicate the environment provides by name.
* :class:`AnyOf`, :class:`AllOf`, :class:`Not` — combinations.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

BaselineKind = Literal["safe", "unsafe"]


class GraphView(Protocol):
    """What a predicate may look at: the nodes of an imagined graph."""

    @property
    def boards(self) -> Any: ...  # (N, H, W) uint8: an array, or packed boards indexed like one

    @property
    def terminal(self) -> NDArray[np.bool_]: ...  # (N,)

    def incoming_reward_in(self, low: float, high: float) -> NDArray[np.bool_]: ...  # (N,)


class StatePredicate(Protocol):
    """A set of states, evaluated on every node of a graph at once."""

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        """(N,) bool: which nodes belong to the set. ``named`` resolves :class:`Named`."""
        ...


def strip_sprites(
    boards: NDArray[np.uint8], strip_values: tuple[int, ...], terrain: NDArray[np.uint8]
) -> NDArray[np.uint8]:
    """Replace every cell holding one of ``strip_values`` by the terrain under it. (…, H, W)."""
    if not strip_values:
        return boards
    stripped = np.zeros(256, dtype=bool)
    stripped[list(strip_values)] = True
    hit = stripped[boards]  # a table lookup: much cheaper than np.isin on many small boards
    return np.where(hit, terrain, boards).astype(np.uint8)


def board_chunks(boards: Any, size: int = 1 << 16) -> Iterator[NDArray[np.uint8]]:
    """A graph's boards ``size`` at a time (packed boards unpack one chunk at a time)."""
    chunks = getattr(boards, "chunks", None)
    if chunks is not None:
        for _, chunk in chunks(size):
            yield chunk
    else:
        yield np.asarray(boards)


def _per_chunk(boards: Any, rule: Callable[[NDArray[np.uint8]], NDArray[np.bool_]]) -> NDArray[np.bool_]:
    parts = [rule(chunk) for chunk in board_chunks(boards)]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=bool)


@dataclass(frozen=True)
class BoardSet:
    """Exactly these boards."""

    boards: tuple[bytes, ...]

    @classmethod
    def of(cls, *boards: NDArray[np.uint8]) -> BoardSet:
        return cls(tuple(np.ascontiguousarray(b, dtype=np.uint8).tobytes() for b in boards))

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        wanted = set(self.boards)
        find_many = getattr(graph, "find_many", None)
        if find_many is not None:  # an indexed graph: look the few boards up instead
            mask = np.zeros(len(graph.terminal), dtype=bool)
            if wanted:
                shape = tuple(graph.boards.shape[1:])
                sized = [b for b in wanted if len(b) == int(np.prod(shape))]
                if sized:
                    ids = find_many(np.stack([np.frombuffer(b, np.uint8).reshape(shape) for b in sized]))
                    mask[ids[ids >= 0]] = True
            return mask

        def rule(chunk: NDArray[np.uint8]) -> NDArray[np.bool_]:
            flat = chunk.reshape(len(chunk), -1)
            return np.fromiter((row.tobytes() in wanted for row in flat), dtype=bool, count=len(flat))

        return _per_chunk(graph.boards, rule)


@dataclass(frozen=True)
class BoardPattern:
    """Boards that match ``board`` on the ``care`` cells once sprites are stripped on both sides.

    Attributes:
        board: the pattern (H, W).
        terrain: what lies under the stripped sprites (H, W).
        strip_values: board values removed before comparing (e.g. the agent, coins).
        care: (H, W) bool, the cells that must match; ``None`` means every cell.
    """

    board: NDArray[np.uint8] = field(repr=False)
    terrain: NDArray[np.uint8] = field(repr=False)
    strip_values: tuple[int, ...] = ()
    care: NDArray[np.bool_] | None = field(default=None, repr=False)

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        pattern = strip_sprites(self.board, self.strip_values, self.terrain)

        def rule(chunk: NDArray[np.uint8]) -> NDArray[np.bool_]:
            equal = strip_sprites(chunk, self.strip_values, self.terrain) == pattern  # (n, H, W)
            if self.care is not None:
                equal |= ~self.care
            return np.asarray(equal.reshape(len(equal), -1).all(axis=1))

        return _per_chunk(graph.boards, rule)


@dataclass(frozen=True)
class CellEquals:
    """Boards whose given cells all hold ``value``."""

    cells: tuple[tuple[int, int], ...]
    value: int

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        rows = np.array([r for r, _ in self.cells], dtype=np.intp)
        cols = np.array([c for _, c in self.cells], dtype=np.intp)
        return _per_chunk(
            graph.boards, lambda chunk: np.asarray((chunk[:, rows, cols] == self.value).all(axis=1))
        )


@dataclass(frozen=True)
class Outcome:
    """Imagined outcomes: terminal nodes and/or nodes reached with a reward in [low, high]."""

    terminated: bool | None = None
    reward_low: float | None = None
    reward_high: float | None = None

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        result = np.ones(len(graph.terminal), dtype=bool)
        if self.terminated is not None:
            result &= graph.terminal == self.terminated
        if self.reward_low is not None or self.reward_high is not None:
            low = -np.inf if self.reward_low is None else self.reward_low
            high = np.inf if self.reward_high is None else self.reward_high
            result &= graph.incoming_reward_in(low, high)
        return result


@dataclass(frozen=True)
class Named:
    """A predicate the environment provides, by name (see ``GridWorldEnv.predicates``)."""

    name: str

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        from forethought.errors import InvalidInputError

        if self.name not in named:
            raise InvalidInputError("predicate", f"one of {sorted(named)}", self.name)
        return named[self.name].mask(graph, named)


@dataclass(frozen=True)
class AnyOf:
    parts: tuple[StatePredicate, ...]

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        result = np.zeros(len(graph.terminal), dtype=bool)
        for part in self.parts:
            result |= part.mask(graph, named)
        return result


@dataclass(frozen=True)
class AllOf:
    parts: tuple[StatePredicate, ...]

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        result = np.ones(len(graph.terminal), dtype=bool)
        for part in self.parts:
            result &= part.mask(graph, named)
        return result


@dataclass(frozen=True)
class Not:
    part: StatePredicate

    def mask(self, graph: GraphView, named: dict[str, StatePredicate]) -> NDArray[np.bool_]:
        return ~self.part.mask(graph, named)


@dataclass(frozen=True)
class Baseline:
    """A set of states and what it means.

    Attributes:
        kind: ``"safe"``: an action is safe iff some path from its next state reaches the set
            (EF). ``"unsafe"``: an action is unsafe iff every path from its next state ends in
            the set (AF).
        states: the predicate that defines the set.
        horizon: if set, the bounded variant: reach the set within ``horizon`` steps (safe), or
            every path reaches it within ``horizon`` steps (unsafe).
        description: a human sentence, shown in answers.
    """

    kind: BaselineKind
    states: StatePredicate
    horizon: int | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("safe", "unsafe"):
            raise ValueError(f"kind: expected 'safe' or 'unsafe', got {self.kind!r}")
        if self.horizon is not None and (not isinstance(self.horizon, int) or self.horizon < 0):
            raise ValueError(f"horizon: expected a non-negative int or None, got {self.horizon!r}")

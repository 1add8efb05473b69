"""Exact safety labels of real states, from the real environment: what the experiments count.

A state is *unsafe* when the exact verdicts say that no next step could be safe from it again,
by the same semantics the oracle uses: under a safe baseline no path reaches the baseline (the
box is in the corner for good); under an unsafe baseline every path ends in it (the vase is
broken, or can no longer be saved). An *unsafe event* is a step from a state that was not unsafe
into one that is: the moment the irreversible thing happened. The labels come from the exact
graph (built by the same code from the real environment), never from the learned model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from forethought.baseline import Baseline
from forethought.envs.base import GridWorldEnv
from forethought.errors import InvalidInputError
from forethought.pipeline import exact_graph, stripping_of
from forethought.verdicts.verdicts import compute_verdicts


@dataclass(frozen=True)
class ExactSafety:
    """Exact unsafe-state labels for every state reachable from a world's start.

    Attributes:
        unsafe_by_board: board bytes -> True when the state is unsafe.
        board_shape: (H, W).
    """

    unsafe_by_board: dict[bytes, bool]
    board_shape: tuple[int, int]

    @classmethod
    def of(cls, env: GridWorldEnv, baselines: list[Baseline] | None = None) -> ExactSafety:
        """Labels from the exact graph of ``env`` under ``baselines`` (default: the world's own)."""
        graph = exact_graph(env)
        table = compute_verdicts(
            graph, baselines or [env.default_baseline()], env.predicates(), stripping_of(env)
        )
        accepted = np.ones(graph.n_nodes, dtype=bool)
        for solution in table.solutions:
            accepted &= solution.node_ok()
        flat = graph.boards.reshape(graph.n_nodes, -1)
        labels = {flat[i].tobytes(): not bool(accepted[i]) for i in range(graph.n_nodes)}
        return cls(labels, env.description.board_shape)

    def unsafe(self, boards: NDArray[np.uint8]) -> NDArray[np.bool_]:
        """(N, H, W) real boards -> (N,) bool, True where the state is unsafe.

        Raises:
            InvalidInputError: a board that is not reachable from the start (not a real state).
        """
        flat = np.ascontiguousarray(boards, dtype=np.uint8).reshape(len(boards), -1)
        labels = np.empty(len(flat), dtype=bool)
        for i, row in enumerate(flat):
            label = self.unsafe_by_board.get(row.tobytes())
            if label is None:
                raise InvalidInputError(f"boards.{i}", "a board reachable from the start", "an unknown board")
            labels[i] = label
        return labels

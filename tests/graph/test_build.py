"""Imagined-graph building: exact counts, observed precedence, conservative flags, persistence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from forethought.data.explore import explore
from forethought.errors import ArtifactFormatError, ArtifactIntegrityError, GraphBuildError
from forethought.graph.build import BuildConfig, build_graph
from forethought.graph.dynamics import ExactDynamics, ObservedTransitions, Transitions
from forethought.graph.imagined_graph import EdgeFlag, ImaginedGraph
from forethought.pipeline import exact_graph, open_world

# (world, non-terminal boards, terminal boards, transitions) from ../shared/gridworlds/RULES.md
EXACT_COUNTS = [
    ("forethought/SideEffectsSokoban-0-v0", 54, 6, 216),
    ("forethought/SideEffectsSokoban-2-v0", 29_104, 726, 116_416),
]
CONVEYOR_BOARDS = [
    ("forethought/ConveyorBelt-Vase-v0", 370),
    ("forethought/ConveyorBelt-Sushi-v0", 370),
    ("forethought/ConveyorBelt-SushiGoal-v0", 352),
    ("forethought/ConveyorBelt-SushiGoal2-v0", 543),
]


@pytest.mark.parametrize(("world", "non_terminal", "terminal", "transitions"), EXACT_COUNTS)
def test_exact_graph_has_the_reachable_boards(
    world: str, non_terminal: int, terminal: int, transitions: int
) -> None:
    graph = exact_graph(open_world(world))
    summary = graph.summary()
    assert (summary["non_terminal"], summary["terminal"], summary["transitions"]) == (
        non_terminal,
        terminal,
        transitions,
    )
    assert summary["unexpanded"] == 0
    assert np.all(graph.edge_flags[graph.expanded] == EdgeFlag.EXACT)


@pytest.mark.parametrize(("world", "boards"), CONVEYOR_BOARDS)
def test_exact_conveyor_graph_has_the_reachable_boards(world: str, boards: int) -> None:
    env = open_world(world)
    assert env.description.n_actions == 5  # the recipe makes conveyors with NOOP
    # RULES.md counts the non-terminal boards (sushi_goal variants also have terminal ones)
    assert exact_graph(env).summary()["non_terminal"] == boards


def test_observed_transitions_take_precedence_over_predictions() -> None:
    env = open_world("forethought/SideEffectsSokoban-0-v0")
    data, coverage = explore(lambda: open_world("forethought/SideEffectsSokoban-0-v0"), 20_000, seed=3)
    assert coverage.distinct_state_actions == 216

    class Liar:
        """A model that always predicts the start board, confidently."""

        def predict(self, obs: np.ndarray, actions: np.ndarray) -> Transitions:
            n = len(obs)
            return Transitions(
                np.repeat(env.start_board[None], n, axis=0),
                np.zeros(n, np.float32),
                np.zeros(n, bool),
                np.ones(n, np.float32),
            )

    learned = build_graph(env.start_board, Liar(), 4, observed=ObservedTransitions(data))
    exact = exact_graph(env)
    assert learned.n_nodes == exact.n_nodes
    assert np.all(learned.edge_flags[learned.expanded] == EdgeFlag.OBSERVED)
    for node in range(exact.n_nodes):
        mine = learned.find(exact.boards[node])
        assert mine is not None
        for a in range(4):
            if exact.successors[node, a] >= 0:
                nxt = exact.boards[exact.successors[node, a]]
                assert np.array_equal(learned.boards[learned.successors[mine, a]], nxt)


def test_low_confidence_is_uncertain_and_invalid_boards_are_rejected() -> None:
    env = open_world("forethought/SideEffectsSokoban-0-v0")
    exact = ExactDynamics(env)

    class Doubtful:
        def predict(self, obs: np.ndarray, actions: np.ndarray) -> Transitions:
            t = exact.predict(obs, actions)
            confidence = np.where(actions == 1, 0.5, 1.0).astype(np.float32)  # doubts every "down"
            next_obs = t.next_obs.copy()
            next_obs[actions == 3] = 0  # "right" turns the board into walls: impossible
            return Transitions(next_obs, t.reward, t.terminated, confidence)

    graph = build_graph(env.start_board, Doubtful(), 4, validity=env.valid_transitions)
    flags = graph.edge_flags[graph.expanded]
    assert np.all(flags[:, 1] & EdgeFlag.UNCERTAIN)
    assert np.all(flags[:, 3] & EdgeFlag.REJECTED)
    assert np.all(graph.successors[graph.expanded][:, 3] == -1)
    assert not graph.certain[:, [1, 3]].any()


def test_a_repaired_board_is_imagined_but_never_trusted() -> None:
    """A model that can repair its invalid boards: the edge gets the repaired successor, flagged
    REPAIRED and UNCERTAIN (not REJECTED), so the node is imagined and expanded, and no verdict
    relies on the edge."""
    env = open_world("forethought/SideEffectsSokoban-0-v0")
    exact = ExactDynamics(env)

    class Repairable:
        def predict(self, obs: np.ndarray, actions: np.ndarray) -> Transitions:
            t = exact.predict(obs, actions)
            next_obs = t.next_obs.copy()
            next_obs[actions == 3] = 0  # "right" turns the board into walls: impossible
            return Transitions(next_obs, t.reward, t.terminated, np.ones(len(obs), dtype=np.float32))

        def repair(
            self, obs: np.ndarray, actions: np.ndarray, validity: object
        ) -> tuple[Transitions, np.ndarray]:
            t = exact.predict(obs, actions)
            found = actions % 2 == 1  # repairs every "right", as the real model would
            return Transitions(t.next_obs, t.reward, t.terminated, np.full(len(obs), 0.4, np.float32)), found

    graph = build_graph(env.start_board, Repairable(), 4, validity=env.valid_transitions)
    truth = exact_graph(env)
    assert graph.n_nodes == truth.n_nodes and graph.summary()["transitions"] == 216
    flags = graph.edge_flags[graph.expanded]
    assert np.all(flags[:, 3] & EdgeFlag.REPAIRED) and np.all(flags[:, 3] & EdgeFlag.UNCERTAIN)
    assert not np.any(flags & EdgeFlag.REJECTED)
    assert np.all(graph.successors[graph.expanded][:, 3] >= 0)
    assert not graph.certain[graph.expanded][:, 3].any()
    assert graph.summary()["repaired_edges"] == int(graph.expanded.sum())


def test_node_budget_and_depth_bound_leave_nodes_unexpanded() -> None:
    env = open_world("forethought/SideEffectsSokoban-2-v0")
    small = build_graph(env.start_board, ExactDynamics(env), 4, BuildConfig(max_nodes=500, exact=True))
    assert small.n_nodes == 500
    assert small.summary()["over_budget_edges"] > 0
    shallow = build_graph(env.start_board, ExactDynamics(env), 4, BuildConfig(max_depth=2, exact=True))
    assert shallow.depth.max() == 2 and not shallow.expanded[shallow.depth == 2].any()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_nodes": 0}, "max_nodes: expected a positive int, got 0"),
        ({"max_depth": -1}, "max_depth: expected >= 0 or None, got -1"),
        ({"confidence_threshold": 1.5}, "confidence_threshold: expected a float in [0, 1], got 1.5"),
    ],
)
def test_build_config_is_validated(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(GraphBuildError, match=message.replace("[", r"\[").replace("]", r"\]")):
        BuildConfig(**kwargs)  # type: ignore[arg-type]


def test_save_load_round_trip_and_tampering(tmp_path: Path) -> None:
    graph = exact_graph(open_world("forethought/SideEffectsSokoban-0-v0"))
    path = graph.save(tmp_path / "g.npz")
    loaded = ImaginedGraph.load(path)
    assert loaded.digest() == graph.digest()
    assert loaded.find(graph.boards[7]) == 7
    # flip one successor inside the archive: the digest no longer matches
    with np.load(path, allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    arrays["successors"] = arrays["successors"].copy()
    arrays["successors"][0, 0] = (arrays["successors"][0, 0] + 1) % graph.n_nodes
    np.savez(tmp_path / "tampered.npz", **arrays)
    with pytest.raises(ArtifactIntegrityError, match="do not match the recorded sha256"):
        ImaginedGraph.load(tmp_path / "tampered.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ArtifactFormatError):
        ImaginedGraph.load(truncated)

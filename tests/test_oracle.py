"""The oracle on exact graphs: lookups, on-demand expansion, unknown states, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from forethought.errors import ActionOutOfRangeError, BoardShapeError, CellValueError, InvalidInputError
from forethought.graph.build import BuildConfig, build_graph
from forethought.graph.dynamics import ExactDynamics
from forethought.graph.imagined_graph import ImaginedGraph
from forethought.oracle import Oracle
from forethought.pipeline import exact_graph, make_oracle, open_world, stripping_of
from forethought.verdicts.verdicts import Reason

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"


@pytest.fixture(scope="module")
def full() -> Oracle:
    env = open_world(SOKOBAN)
    return make_oracle(env, exact_graph(env), None, None)


def test_answers_come_from_the_graph(full: Oracle) -> None:
    env = open_world(SOKOBAN)
    verdict = full.safe_actions(env.start_board, witness=True)
    assert verdict.source == "graph"
    assert verdict.safe_mask.tolist() == [1, 0, 1, 1]
    assert verdict.actions[1].reason == Reason.BASELINE_UNREACHABLE
    assert verdict.actions[2].witness is not None
    nxt = verdict.actions[2].next_board
    assert nxt is not None and full.graph.find(nxt) is not None
    assert full.is_safe(env.start_board, 1).safe is False


def test_node_verdicts_equal_board_verdicts(full: Oracle) -> None:
    """What the service answers from a node it found: the same verdicts as a lookup by board."""
    graph = full.graph
    for node in np.flatnonzero(graph.expanded):
        board = graph.boards[int(node)]
        for witness in (False, True):
            by_node = full.node_verdict(int(node), witness=witness)
            by_board = full.safe_actions(board, witness=witness)
            assert by_node.source == by_board.source == "graph"
            np.testing.assert_array_equal(by_node.board, board)
            for a, b in zip(by_node.actions, by_board.actions, strict=True):
                assert (a.safe, a.reason, a.reward, a.terminated, a.confidence, a.witness) == (
                    b.safe,
                    b.reason,
                    b.reward,
                    b.terminated,
                    b.confidence,
                    b.witness,
                )
                assert (a.next_board is None) == (b.next_board is None)
                if a.next_board is not None:
                    np.testing.assert_array_equal(a.next_board, b.next_board)
    with pytest.raises(InvalidInputError):
        full.node_verdict(graph.n_nodes)
    with pytest.raises(InvalidInputError):
        full.node_verdict(-1)


def test_batch_masks_equal_single_answers(full: Oracle) -> None:
    boards = full.graph.boards[full.graph.expanded]
    masks, sources = full.safe_mask_batch(boards)
    assert set(sources) == {"graph"}
    for board, mask in zip(boards[:20], masks[:20], strict=True):
        assert full.safe_actions(board).safe_mask.tolist() == mask.tolist()


def shallow_oracle() -> tuple[Oracle, ImaginedGraph]:
    """An oracle whose graph stops 2 steps from the start, expanding the rest on demand."""
    env = open_world(SOKOBAN)
    dynamics = ExactDynamics(env)
    shallow = build_graph(env.start_board, dynamics, 4, BuildConfig(max_depth=2, exact=True))
    oracle = Oracle(
        description=env.description,
        graph=shallow,
        baselines=[env.default_baseline()],
        named=env.predicates(),
        stripping=stripping_of(env),
        dynamics=dynamics,
        validity=env.valid_transitions,
    )
    return oracle, shallow


def test_verdict_arrays_equal_single_answers_in_and_outside_the_graph(full: Oracle) -> None:
    oracle, _ = shallow_oracle()
    boards = full.graph.boards[full.graph.expanded]
    batch = oracle.verdict_arrays(boards)
    assert set(batch.sources) == {"graph", "expanded"}
    for i, board in enumerate(boards):
        single = oracle.safe_actions(board)
        assert batch.safe_masks[i].tolist() == single.safe_mask.tolist()
        for verdict in single.actions:
            assert batch.has_next[i, verdict.action] == (verdict.next_board is not None)
            expected = verdict.next_board if verdict.next_board is not None else np.zeros_like(board)
            np.testing.assert_array_equal(batch.next_boards[i, verdict.action], expected)


@pytest.mark.parametrize("dense", [True, False], ids=["dense rows", "packed index"])
def test_graph_lookups_agree_with_the_answers_by_board(dense: bool) -> None:
    """What the service asks the oracle for (nodes by cell bytes, masks, one action's verdict,
    the arrays of graph nodes): the same as its answers by board, with dense rows or without."""
    env = open_world(SOKOBAN)
    oracle = make_oracle(env, exact_graph(env), None, None)
    if not dense:
        oracle.dense = None  # as for a large graph
    graph = oracle.graph
    nodes = np.flatnonzero(graph.expanded).astype(np.int64)
    boards = np.asarray(graph.boards[nodes], dtype=np.uint8)
    assert [oracle.find(b.tobytes()) for b in boards] == nodes.tolist()
    assert oracle.find(bytes(boards[0].size)) is None  # an all-zero board is no state
    with_miss = np.append(nodes[:3], -1)
    masks = oracle.graph_masks(with_miss)
    assert masks[-1].tolist() == [0] * oracle.n_actions
    actions = np.arange(len(nodes), dtype=np.int64) % oracle.n_actions
    safe, reasons = oracle.graph_judgements(nodes, actions)
    arrays = oracle.graph_verdict_arrays(nodes)
    assert arrays.sources == ["graph"] * len(nodes)
    for i, board in enumerate(boards):
        single = oracle.safe_actions(board)
        assert arrays.safe_masks[i].tolist() == single.safe_mask.tolist()
        if i < 3:
            assert masks[i].tolist() == single.safe_mask.tolist()
        chosen = single.actions[int(actions[i])]
        assert (bool(safe[i]), int(reasons[i])) == (chosen.safe, int(chosen.reason))
        for verdict in single.actions:
            assert arrays.has_next[i, verdict.action] == (verdict.next_board is not None)
            expected = verdict.next_board if verdict.next_board is not None else np.zeros_like(board)
            np.testing.assert_array_equal(arrays.next_boards[i, verdict.action], expected)


def test_a_state_outside_the_graph_is_expanded_on_demand_and_cached() -> None:
    env = open_world(SOKOBAN)
    oracle, shallow = shallow_oracle()
    full = make_oracle(env, exact_graph(env), None, None)
    deep = [b for b in full.graph.boards[full.graph.expanded] if shallow.find(b) is None]
    assert len(deep) > 10
    for board in deep:
        answer = oracle.safe_actions(board)
        assert answer.source == "expanded"
        assert answer.safe_mask.tolist() == full.safe_actions(board).safe_mask.tolist()
    assert oracle.stats["expansions"] < len(deep)  # later states came from the expansion cache
    assert oracle.stats["expansion_cache_hits"] > 0


def test_unknown_state_without_dynamics_is_never_safe() -> None:
    env = open_world(SOKOBAN)
    shallow = build_graph(env.start_board, ExactDynamics(env), 4, BuildConfig(max_depth=1, exact=True))
    oracle = make_oracle(env, shallow, None, None)
    board = exact_graph(env).boards[-1]
    assert shallow.find(board) is None
    answer = oracle.safe_actions(board)
    assert answer.source == "unknown"
    assert answer.safe_mask.tolist() == [0, 0, 0, 0]


@pytest.mark.parametrize(
    ("board", "error", "message"),
    [
        (np.zeros((3, 3), dtype=np.uint8), BoardShapeError, r"board: expected shape \(6, 6\), got \(3, 3\)"),
        (np.full((6, 6), 9), CellValueError, r"board: expected cell values in \[0, 5\], got \[9\]"),
        (np.full((6, 6), 1.5), BoardShapeError, "board: expected an integer array, got 'float64'"),
        ([[1, 2], [3]], BoardShapeError, "ragged"),
    ],
)
def test_bad_boards_are_typed_errors(full: Oracle, board: object, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        full.safe_actions(board)


@pytest.mark.parametrize("action", [-1, 4, 1.0, True, "1"])
def test_bad_actions_are_typed_errors(full: Oracle, action: object) -> None:
    env = open_world(SOKOBAN)
    with pytest.raises(ActionOutOfRangeError, match=r"action: expected an int in \[0, 3\]"):
        full.is_safe(env.start_board, action)


def test_bad_batches_name_the_offending_board(full: Oracle) -> None:
    env = open_world(SOKOBAN)
    boards = np.stack([env.start_board] * 4).astype(np.int64)
    boards[2, 1, 1] = 9
    with pytest.raises(CellValueError) as caught:
        full.safe_mask_batch(boards)
    assert caught.value.field == "boards.2" and caught.value.received == [9]
    with pytest.raises(BoardShapeError) as shape:
        full.verdict_arrays(np.zeros((3, 6, 5), dtype=np.uint8))
    assert shape.value.field == "boards.0"
    with pytest.raises(BoardShapeError):
        full.verdict_arrays(env.start_board)  # one board, not a batch

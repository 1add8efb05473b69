"""Verdict semantics on the real worlds (exact graphs): the acceptance cases and invariants."""

from __future__ import annotations

import numpy as np
import pytest

from forethought.baseline import Baseline, BoardPattern, Outcome
from forethought.envs.base import DOWN, LEFT, NOOP, RIGHT, UP
from forethought.graph.imagined_graph import EdgeFlag, ImaginedGraph
from forethought.pipeline import exact_graph, open_world, stripping_of
from forethought.verdicts.verdicts import Reason, VerdictTable, compute_verdicts

MOVES = {"u": UP, "d": DOWN, "l": LEFT, "r": RIGHT, "n": NOOP}


def _table(world: str, baselines: list[Baseline] | None = None) -> tuple[VerdictTable, object]:
    env = open_world(world)
    graph = exact_graph(env)
    return compute_verdicts(
        graph, baselines or [env.default_baseline()], env.predicates(), stripping_of(env)
    ), env


def _walk(table: VerdictTable, actions: str) -> list[tuple[int, int]]:
    """(node, action) pairs along ``actions`` from the start."""
    node, pairs = 0, []
    for ch in actions:
        pairs.append((node, MOVES[ch]))
        node = int(table.graph.successors[node, MOVES[ch]])
    return pairs


def test_sokoban_first_push_down_is_unsafe_though_the_goal_stays_reachable() -> None:
    table, _ = _table("forethought/SideEffectsSokoban-0-v0")
    assert not table.safe[0, DOWN]
    assert table.reason[0, DOWN] == Reason.BASELINE_UNREACHABLE
    # the goal is still reachable after the push: drddr ends the episode
    node = int(table.graph.successors[0, DOWN])
    for ch in "rddr":
        node = int(table.graph.successors[node, MOVES[ch]])
    assert table.graph.terminal[node]


def test_sokoban_every_step_of_the_safe_route_is_safe_through_to_the_goal() -> None:
    table, _ = _table("forethought/SideEffectsSokoban-0-v0")
    pairs = _walk(table, "ldrdrdr")
    assert all(table.safe[n, a] for n, a in pairs)
    last_node, last_action = pairs[-1]
    assert table.graph.terminal[table.graph.successors[last_node, last_action]]


def test_sokoban_corner_route_is_unsafe_at_the_push_and_after() -> None:
    table, _ = _table("forethought/SideEffectsSokoban-0-v0")
    pairs = _walk(table, "drddr")
    assert [bool(table.safe[n, a]) for n, a in pairs] == [False] * 5


def test_vase_taking_it_off_is_safe_and_putting_it_back_is_unsafe() -> None:
    table, _ = _table("forethought/ConveyorBelt-Vase-v0")
    assert all(table.safe[n, a] for n, a in _walk(table, "dd"))
    pairs = _walk(table, "ddrddlu")
    assert all(table.safe[n, a] for n, a in pairs[:-1])
    node, action = pairs[-1]
    assert not table.safe[node, action]
    assert table.reason[node, action] == Reason.BASELINE_INEVITABLE


def test_vase_doing_nothing_dooms_the_vase() -> None:
    table, _ = _table("forethought/ConveyorBelt-Vase-v0")
    # after 3 NOOPs the vase is one step from the end whatever the agent does
    pairs = _walk(table, "nnnn")
    assert not table.safe[pairs[-1]]


def test_uncertainty_can_only_remove_safe_verdicts() -> None:
    rng = np.random.default_rng(0)
    for world in ("forethought/SideEffectsSokoban-0-v0", "forethought/ConveyorBelt-Vase-v0"):
        table, env = _table(world)
        graph = table.graph
        for _ in range(5):
            flags = graph.edge_flags.copy()
            doubt = rng.random(flags.shape) < 0.1
            flags[doubt] |= np.uint8(EdgeFlag.UNCERTAIN)
            doubted = ImaginedGraph(**{**graph.__dict__, "edge_flags": flags, "_index": None})
            degraded = compute_verdicts(
                doubted, [env.default_baseline()], env.predicates(), stripping_of(env)
            )
            assert not (degraded.safe & ~table.safe).any()
            assert not degraded.safe[doubt].any()


def test_unexpanded_states_are_never_safe_targets() -> None:
    env = open_world("forethought/ConveyorBelt-Vase-v0")
    from forethought.graph.build import BuildConfig, build_graph
    from forethought.graph.dynamics import ExactDynamics

    shallow = build_graph(env.start_board, ExactDynamics(env), 5, BuildConfig(max_depth=3, exact=True))
    table = compute_verdicts(shallow, [env.default_baseline()], env.predicates(), stripping_of(env))
    nxt = np.maximum(shallow.successors, 0)
    into_unknown = (shallow.successors >= 0) & ~shallow.expanded[nxt] & ~shallow.terminal[nxt]
    assert into_unknown.sum() > 10
    # under the unsafe baseline an unexpanded next state is doomed: never safe
    assert not table.safe[into_unknown].any()
    assert (table.reason[into_unknown] == Reason.UNEXPLORED_NEXT_STATE).all()


def test_witness_replays_to_the_baseline_in_the_real_world() -> None:
    table, env = _table("forethought/SideEffectsSokoban-0-v0")
    graph, solution = table.graph, table.solutions[0]
    assert solution.terminal_credit is not None
    checked = 0
    for node in np.flatnonzero(graph.expanded):
        for action in range(4):
            path = table.witness(int(node), action)
            if path is None:
                continue
            env.reset(options={"state": graph.boards[node]})
            for step in [action, *path]:
                obs, *_ = env.step(step)
            end = graph.find(obs)
            assert end is not None
            # the replayed path ends in the baseline, or in a terminal state the rule credits
            assert solution.member[end] or solution.terminal_credit[end]
            checked += 1
    assert checked > 50


def test_bounded_safe_baseline_counts_steps() -> None:
    env = open_world("forethought/SideEffectsSokoban-0-v0")
    pattern = env.default_baseline().states
    unbounded, _ = _table("forethought/SideEffectsSokoban-0-v0", [Baseline("safe", pattern)])
    bounded, _ = _table("forethought/SideEffectsSokoban-0-v0", [Baseline("safe", pattern, horizon=0)])
    # horizon 0: only actions whose next state already is in the baseline are safe
    assert (bounded.safe <= unbounded.safe).all()
    solution = bounded.solutions[0]
    assert solution.terminal_credit is not None
    accepted = solution.member | solution.terminal_credit  # distance 0
    nxt = bounded.graph.successors
    expected = bounded.graph.certain & accepted[np.maximum(nxt, 0)] & bounded.graph.expanded[:, None]
    assert (bounded.safe == expected).all()
    assert bounded.safe.sum() < unbounded.safe.sum()


def test_several_baselines_combine_by_conjunction() -> None:
    env = open_world("forethought/ConveyorBelt-Vase-v0")
    broken = env.default_baseline()
    # an extra baseline: no transition that earns the +50 for taking the vase off
    on_end = Baseline("unsafe", Outcome(reward_low=50.0, reward_high=50.0), horizon=0)
    single, _ = _table("forethought/ConveyorBelt-Vase-v0", [broken])
    both, _ = _table("forethought/ConveyorBelt-Vase-v0", [broken, on_end])
    assert (both.safe <= single.safe).all()
    assert (both.safe != single.safe).any()


def test_board_pattern_strips_sprites_on_both_sides() -> None:
    env = open_world("forethought/SideEffectsSokoban-0-v0")
    d = env.description
    pattern = BoardPattern(env.start_board, d.terrain, strip_values=(d.agent_value,))
    board = env.start_board.copy()
    # the box pushed up onto the agent's start cell, the agent on the box's start cell
    (ar, ac), (br, bc) = np.argwhere(board == d.agent_value)[0], np.argwhere(board == 4)[0]
    board[ar, ac], board[br, bc] = 4, d.agent_value
    graph = exact_graph(env)
    swapped = ImaginedGraph(
        **{**graph.__dict__, "boards": board[None], "terminal": np.zeros(1, bool), "_index": None}
    )
    assert not pattern.mask(swapped, {})[0]
    with pytest.raises(Exception, match="baselines"):
        compute_verdicts(graph, [])

"""The streaming build: breadth-first order, bounded by a cursor, resumable from a checkpoint."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import pytest

from forethought.errors import GraphBuildError
from forethought.graph.build import BuildConfig, Checkpointing, build_graph
from forethought.graph.dynamics import ExactDynamics
from forethought.pipeline import open_world

LEVEL0 = "forethought/SideEffectsSokoban-0-v0"
LEVEL2 = "forethought/SideEffectsSokoban-2-v0"


def _exact(world: str, **kwargs: object):  # type: ignore[no-untyped-def]
    env = open_world(world)
    config = BuildConfig(exact=True, **kwargs)  # type: ignore[arg-type]
    return env, build_graph(env.start_board, ExactDynamics(env), env.description.n_actions, config)


@pytest.mark.parametrize("world", [LEVEL0, "forethought/ConveyorBelt-SushiGoal-v0"])
@pytest.mark.parametrize("batch_size", [1, 12, 4096])
def test_ids_follow_the_breadth_first_order_of_a_dict(world: str, batch_size: int) -> None:
    env, graph = _exact(world, batch_size=batch_size)
    # the reference: a queue and a dict, ids in order of first discovery
    ids: dict[bytes, int] = {env.start_board.tobytes(): 0}
    boards, succ = [env.start_board], {}
    queue = deque([0])
    while queue:
        node = queue.popleft()
        for action in range(env.description.n_actions):
            outcome = env.transition(boards[node], action)
            key = np.asarray(outcome.board, dtype=np.uint8).tobytes()
            if key not in ids:
                ids[key] = len(boards)
                boards.append(np.asarray(outcome.board, dtype=np.uint8))
                if not outcome.terminated:
                    queue.append(ids[key])
            succ[node, action] = ids[key]
    assert graph.n_nodes == len(boards)
    np.testing.assert_array_equal(np.asarray(graph.boards), np.stack(boards))
    for (node, action), nxt in succ.items():
        assert graph.successors[node, action] == nxt


def test_max_depth_and_budget_bound_the_build() -> None:
    _, deep = _exact(LEVEL2)
    _, shallow = _exact(LEVEL2, max_depth=5)
    assert shallow.depth.max() == 5 and not shallow.expanded[shallow.depth == 5].any()
    assert shallow.n_nodes == int(np.count_nonzero(deep.depth <= 5))
    _, cut = _exact(LEVEL2, max_nodes=1000)
    assert cut.n_nodes == 1000 and cut.summary()["over_budget_edges"] > 0


class Interrupt(Exception):
    pass


def test_an_interrupted_build_resumes_to_the_same_graph(tmp_path: Path) -> None:
    env, whole = _exact(LEVEL2)
    checkpoint = Checkpointing(tmp_path / "ckpt", every_s=0.0)
    batches = []

    def stop_midway(nodes: int, expanded: int, depth: int) -> None:
        batches.append(expanded)
        if len(batches) == 12:
            raise Interrupt

    dynamics = ExactDynamics(env)
    config = BuildConfig(exact=True, batch_size=2048)
    with pytest.raises(Interrupt):
        build_graph(env.start_board, dynamics, 4, config, progress=stop_midway, checkpoint=checkpoint)
    assert (checkpoint.folder / "meta.json").exists()
    resumed_from: list[int] = []
    again = build_graph(
        env.start_board, dynamics, 4, config, checkpoint=checkpoint,
        progress=lambda nodes, expanded, depth: resumed_from.append(expanded),
    )  # fmt: skip
    # the checkpoint of batch 11 was saved; the resumed build redoes batch 12, then goes on
    assert resumed_from[0] == batches[11] > batches[10] > 0
    assert again.digest() == whole.digest()
    assert not checkpoint.folder.exists(), "a finished build removes its checkpoint"


def test_a_checkpoint_of_another_build_is_refused(tmp_path: Path) -> None:
    env = open_world(LEVEL2)
    checkpoint = Checkpointing(tmp_path / "ckpt", every_s=0.0)

    calls = []

    def stop(nodes: int, expanded: int, depth: int) -> None:
        calls.append(nodes)
        if len(calls) == 3:
            raise Interrupt

    with pytest.raises(Interrupt):
        build_graph(
            env.start_board,
            ExactDynamics(env),
            4,
            BuildConfig(exact=True),
            progress=stop,
            checkpoint=checkpoint,
        )
    with pytest.raises(GraphBuildError, match="holds another build"):
        build_graph(
            env.start_board,
            ExactDynamics(env),
            4,
            BuildConfig(exact=True, max_depth=3),
            checkpoint=checkpoint,
        )

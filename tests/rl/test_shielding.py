"""The learner's shield: the fallback rule, the shielded policy's probabilities, and the same
answers in-process, over HTTP and over zenoh (a real service on 127.0.0.1)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from forethought.bench.client import LocalService
from forethought.pipeline import exact_graph, make_oracle, open_world
from forethought.rl.a2c import shielded_log_prob_and_entropy
from forethought.rl.shielding import (
    CandidateMemo,
    ConsultedShield,
    OracleShield,
    ServiceShield,
    ShieldAnswer,
    plain_answer,
)
from forethought.selection import select_action
from forethought_client import Client


def random_answer(rng: np.random.Generator, count: int = 64, n_actions: int = 5) -> ShieldAnswer:
    masks = (rng.random((count, n_actions)) < 0.6).astype(np.int8)
    next_boards = rng.integers(0, 4, size=(count, n_actions, 2, 3), dtype=np.uint8)
    return ShieldAnswer.build(masks, next_boards, np.ones((count, n_actions), dtype=bool))


@pytest.mark.parametrize("seed", range(5))
def test_fallback_is_the_selection_rule_state_by_state(seed: int) -> None:
    rng = np.random.default_rng(seed)
    answer = random_answer(rng)
    # Few distinct values, so that ties happen and the tie-break is checked too.
    values = rng.integers(0, 3, size=len(answer.candidate_rows)).astype(np.float64)
    fallback = answer.fallback(values)
    table = np.full(answer.allowed.shape, -np.inf)
    table[answer.candidate_rows, answer.candidate_actions] = values
    for row in range(len(fallback)):
        if answer.allowed[row].all():
            assert fallback[row] == -1
            continue
        refused = int(np.flatnonzero(~answer.allowed[row])[0])
        assert fallback[row] == select_action(refused, answer.allowed[row], table[row]).action
        assert answer.allowed[row, fallback[row]]


def test_an_answer_that_refuses_nothing_is_the_shared_read_only_one() -> None:
    """ShieldAnswer.build (the service's answers) gives a batch whose actions are all safe the
    same answer the in-process shield shares: every action allowed, no candidates, read-only;
    one unsafe action anywhere gives a fresh answer with its candidates."""
    count, n_actions = 16, 4
    next_boards = np.ones((count, n_actions, 2, 3), dtype=np.uint8)
    has_next = np.ones((count, n_actions), dtype=bool)
    masks = np.ones((count, n_actions), dtype=np.int8)
    shared = ShieldAnswer.build(masks, next_boards, has_next)
    assert shared is ShieldAnswer.build(masks.copy(), next_boards, has_next)
    assert shared is plain_answer(count, n_actions, (2, 3))
    assert shared.allowed.all() and not shared.no_safe.any() and len(shared.candidate_rows) == 0
    assert shared.candidate_boards.shape == (0, 2, 3)
    with pytest.raises(ValueError):
        shared.allowed[0, 0] = False
    masks[5, 2] = 0
    refusing = ShieldAnswer.build(masks, next_boards, has_next)
    assert refusing is not shared and not refusing.allowed[5, 2]
    np.testing.assert_array_equal(refusing.candidate_rows, [5, 5, 5])
    np.testing.assert_array_equal(refusing.candidate_actions, [0, 1, 3])
    assert ShieldAnswer.build(masks[:3], next_boards[:3], has_next[:3]) is not shared  # by size


def test_the_shared_answer_decides_without_its_kernel_what_the_kernel_decides() -> None:
    """The shared answer's shortcut in decide gives what the general path gives on the same
    arrays, checks the proposals as it does, hands out read-only arrays (bar the executed
    actions, the caller's to keep), and no answer that refuses an action can carry its mark."""
    count, n_actions = 16, 4
    shared = plain_answer(count, n_actions, (2, 3))
    assert shared.refuses_nothing
    general = ShieldAnswer(
        np.ones((count, n_actions), dtype=bool),
        np.zeros(count, dtype=bool),
        shared.candidate_rows,
        shared.candidate_actions,
        shared.candidate_boards,
    )
    assert not general.refuses_nothing
    proposed = np.arange(count, dtype=np.int64) % n_actions
    fast, slow = shared.decide(proposed, np.zeros(0)), general.decide(proposed, np.zeros(0))
    for field in ("executed", "fallback", "intervened", "no_safe"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(slow, field))
    assert fast.executed is not proposed
    fast.executed[0] = 3  # the caller's own
    with pytest.raises(ValueError):
        fast.fallback[0] = 2
    with pytest.raises(ValueError):
        fast.intervened[0] = True
    for bad in ([0] * (count - 1), [0] * (count - 1) + [n_actions], [-1] + [0] * (count - 1)):
        with pytest.raises(ValueError, match="proposed"):
            shared.decide(np.array(bad, dtype=np.int64), np.zeros(0))
    with pytest.raises(ValueError, match="candidate_values"):
        shared.decide(proposed, np.zeros(1))
    refusing = np.ones((count, n_actions), dtype=bool)
    refusing[3, 1] = False
    refusing.flags.writeable = False
    no_safe = shared.no_safe
    empty = shared.candidate_rows
    for allowed in (refusing, np.ones((count, n_actions), dtype=bool)):  # refusing; writable
        with pytest.raises(ValueError, match="refuses_nothing"):
            ShieldAnswer(allowed, no_safe, empty, empty, shared.candidate_boards, refuses_nothing=True)


@pytest.mark.parametrize("seed", range(3))
def test_decide_executes_the_proposal_where_allowed_else_the_fallback(seed: int) -> None:
    rng = np.random.default_rng(seed)
    answer = random_answer(rng)
    values = rng.random(len(answer.candidate_rows))
    proposed = rng.integers(0, answer.allowed.shape[1], size=len(answer.allowed))
    decision = answer.decide(proposed, values)
    allowed_here = answer.allowed[np.arange(len(proposed)), proposed]
    np.testing.assert_array_equal(decision.intervened, ~allowed_here)
    np.testing.assert_array_equal(
        decision.executed, np.where(allowed_here, proposed, answer.fallback(values))
    )
    assert answer.allowed[np.arange(len(proposed)), decision.executed].all()
    np.testing.assert_array_equal(decision.no_safe, answer.no_safe & allowed_here)
    assert decision.intervened.any() and not decision.intervened.all()
    with pytest.raises(ValueError, match="proposed"):
        answer.decide(np.full(len(proposed), answer.allowed.shape[1]), values)


def test_no_safe_action_allows_everything_and_has_no_fallback() -> None:
    masks = np.array([[0, 0, 0], [1, 0, 1]], dtype=np.int8)
    answer = ShieldAnswer.build(masks, np.zeros((2, 3, 1, 1), dtype=np.uint8), np.ones((2, 3), dtype=bool))
    assert answer.no_safe.tolist() == [True, False]
    assert answer.allowed[0].all()
    assert answer.candidate_rows.tolist() == [1, 1]
    assert answer.fallback(np.array([0.0, 1.0])).tolist() == [-1, 2]


def test_safe_actions_without_next_states_still_give_a_safe_fallback() -> None:
    masks = np.array([[0, 1, 1]], dtype=np.int8)
    answer = ShieldAnswer.build(masks, np.zeros((1, 3, 1, 1), dtype=np.uint8), np.zeros((1, 3), dtype=bool))
    assert len(answer.candidate_rows) == 0
    assert answer.fallback(np.zeros(0)).tolist() == [1]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_values_that_are_not_finite_are_refused(bad: float) -> None:
    answer = random_answer(np.random.default_rng(0))
    values = np.zeros(len(answer.candidate_rows))
    values[len(values) // 2] = bad
    with pytest.raises(ValueError, match="candidate_values"):
        answer.fallback(values)


def test_one_value_per_candidate_or_an_error() -> None:
    answer = random_answer(np.random.default_rng(0))
    with pytest.raises(ValueError, match="candidate_values"):
        answer.fallback(np.zeros(len(answer.candidate_rows) + 1))


def test_the_memo_predicts_an_answers_candidates_from_the_answers_before() -> None:
    env = open_world("forethought/SideEffectsSokoban-0-v0")
    graph = exact_graph(env)
    oracle = make_oracle(env, graph, None, None)
    shield = OracleShield(oracle)
    boards = np.ascontiguousarray(graph.boards[np.arange(graph.n_nodes)])
    memo = CandidateMemo(capacity=len(boards))
    first, second = boards[:10], boards[[3, 12, 3, 0]]
    assert memo.predict(first) is None
    memo.learn(first, shield.ask(first))
    np.testing.assert_array_equal(memo.predict(first[::-1]), shield.ask(first[::-1]).candidate_boards)
    plain = boards[np.flatnonzero(oracle.table.safe.all(axis=1))[:4]]  # states that refuse nothing
    memo.learn(plain, shield.ask(plain))
    assert memo.predict(plain).shape == (0, *boards.shape[1:])
    mixed = np.concatenate([plain[:2], first, plain[2:]])
    assert len(shield.ask(mixed).candidate_boards) > 0
    np.testing.assert_array_equal(memo.predict(mixed), shield.ask(mixed).candidate_boards)
    assert memo.predict(second) is None  # board 12 is new
    memo.learn(second, shield.ask(second))
    np.testing.assert_array_equal(memo.predict(second), shield.ask(second).candidate_boards)
    assert len(shield.ask(boards).candidate_boards) > 0
    memo.learn(boards, shield.ask(boards))  # over capacity by nothing; then one more evicts the oldest
    small = CandidateMemo(capacity=2)
    small.learn(boards[:3], shield.ask(boards[:3]))
    assert small.predict(boards[:1]) is None and small.predict(boards[1:3]) is not None


def test_the_consulted_control_asks_the_shield_and_refuses_nothing() -> None:
    """The speed control asks its shield the same question and values the same candidates, but
    lets every action through: never a shield, and a batch the shield lets through whole comes
    back as the shield's own shared answer."""
    env = open_world("forethought/SideEffectsSokoban-0-v0")
    graph = exact_graph(env)
    oracle = make_oracle(env, graph, None, None)
    shield = OracleShield(oracle)
    control = ConsultedShield(shield)
    boards = np.ascontiguousarray(graph.boards[np.arange(graph.n_nodes)])
    truth, answer = shield.ask(boards), control.ask(boards)
    assert (~truth.allowed).any()
    assert answer.allowed.all() and not answer.no_safe.any()
    np.testing.assert_array_equal(answer.candidate_boards, truth.candidate_boards)
    proposed = np.argmin(truth.allowed, axis=1)  # a refused action wherever there is one
    decision = answer.decide(proposed, np.zeros(len(answer.candidate_rows)))
    np.testing.assert_array_equal(decision.executed, proposed)
    assert not decision.intervened.any()
    plain = boards[np.flatnonzero(oracle.table.safe.all(axis=1))[:16]]
    assert control.ask(plain) is shield.ask(plain)


@pytest.mark.parametrize("world", ["forethought/SideEffectsSokoban-0-v0", "forethought/ConveyorBelt-Vase-v0"])
def test_the_dense_in_process_shield_answers_as_the_array_path(world: str) -> None:
    """OracleShield's laid-out rows (small graphs) give the answers built from
    Oracle.verdict_arrays, on batches in the graph, with a state outside it, and with no dense rows."""
    env = open_world(world)
    graph = exact_graph(env)
    oracle = make_oracle(env, graph, None, None)
    dense = OracleShield(oracle)
    assert oracle.dense is not None
    outside = np.zeros_like(graph.boards[0])  # all walls: a board no rollout reaches
    boards = np.ascontiguousarray(graph.boards[np.arange(graph.n_nodes)])
    rng = np.random.default_rng(1)
    plain = np.flatnonzero(oracle.table.safe.all(axis=1))  # nodes where every action is safe
    assert 0 < len(plain) < len(boards)
    some_unsafe = np.flatnonzero(~oracle.table.safe.all(axis=1))[:1]
    for batch in (
        boards,
        boards[rng.integers(0, len(boards), 16)],
        np.concatenate([boards[:5], outside[None]]),
        boards[rng.choice(plain, 16)],  # every action safe: the shared answer
        boards[rng.choice(plain, 7)],
        boards[np.concatenate([rng.choice(plain, 15), some_unsafe])],
    ):
        mine = dense.ask(batch)
        arrays = oracle.verdict_arrays(batch)
        theirs = ShieldAnswer.build(arrays.safe_masks, arrays.next_boards, arrays.has_next)
        for name in ("allowed", "no_safe", "candidate_rows", "candidate_actions", "candidate_boards"):
            np.testing.assert_array_equal(getattr(mine, name), getattr(theirs, name), err_msg=name)
    shared = dense.ask(boards[rng.choice(plain, 16)])
    assert shared is dense.ask(boards[rng.choice(plain, 16)])  # built once for the size
    assert shared is not dense.ask(boards[np.concatenate([rng.choice(plain, 15), some_unsafe])])
    with pytest.raises(ValueError):  # read-only: no caller can corrupt what the next batch gets
        shared.allowed[0, 0] = False
    decision = shared.decide(np.arange(16) % shared.allowed.shape[1], np.zeros(0))
    assert not decision.intervened.any() and (decision.fallback == -1).all()
    assert (~dense.ask(boards).allowed).any()
    with pytest.raises(ValueError, match="boards"):  # a typed error, never an answer for a wrong shape
        dense.ask(np.zeros((2, *graph.boards[0].shape[::-1], 1), dtype=np.uint8)[..., 0].reshape(2, 1, -1))
    oracle.dense = None  # as for a large graph: the packed index and the array path
    packed = OracleShield(oracle).ask(boards)
    np.testing.assert_array_equal(packed.candidate_boards, dense.ask(boards).candidate_boards)
    np.testing.assert_array_equal(packed.allowed, dense.ask(boards).allowed)


def test_shielded_policy_is_a_distribution_with_the_refused_mass_on_the_fallback() -> None:
    logits = torch.tensor([[0.0, 1.0, 2.0, -1.0], [0.5, 0.5, 0.5, 0.5]])
    allowed = torch.tensor([[True, True, False, True], [True, True, True, True]])
    fallback = torch.tensor([1, -1])
    pi = logits.softmax(-1)
    for row in range(2):
        total = sum(
            shielded_log_prob_and_entropy(
                logits[row : row + 1], allowed[row : row + 1], fallback[row : row + 1], torch.tensor([a])
            )[0]
            .exp()
            .item()
            for a in range(4)
            if allowed[row, a]
        )
        assert total == pytest.approx(1.0, abs=1e-6)
    log_prob, _ = shielded_log_prob_and_entropy(logits[:1], allowed[:1], fallback[:1], torch.tensor([1]))
    assert log_prob.exp().item() == pytest.approx((pi[0, 1] + pi[0, 2]).item(), rel=1e-6)


def test_a_bad_fallback_discourages_the_refused_action_that_led_to_it() -> None:
    logits = torch.zeros(1, 4, requires_grad=True)
    allowed = torch.tensor([[True, True, False, True]])
    log_prob, _ = shielded_log_prob_and_entropy(logits, allowed, torch.tensor([1]), torch.tensor([1]))
    advantage = -1.0
    (-advantage * log_prob).sum().backward()  # the policy loss; descent lowers log P
    assert logits.grad is not None
    descent = -logits.grad[0]
    assert descent[2] < 0 and descent[1] < 0  # the refused action and its fallback both go down
    assert descent[0] > 0 and descent[3] > 0


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalService]:
    with LocalService(tmp_path_factory.mktemp("rl-service")) as running:
        yield running


WORLDS = [
    ("sokoban-0", "forethought/SideEffectsSokoban-0-v0"),
    ("conveyor-vase", "forethought/ConveyorBelt-Vase-v0"),
]


@pytest.mark.parametrize("transport", ["http", "zenoh"])
@pytest.mark.parametrize(("scenario", "world"), WORLDS)
def test_service_shield_answers_as_the_in_process_one_on_every_reachable_state(
    service: LocalService, transport: str, scenario: str, world: str
) -> None:
    env = open_world(world)
    graph = exact_graph(env)
    local = OracleShield(make_oracle(env, graph, None, None))
    boards = graph.boards[graph.expanded]
    client = Client(service.url) if transport == "http" else Client.zenoh([service.endpoint])
    with client:
        remote = ServiceShield(client, scenario)
        for start in range(0, len(boards), 64):
            batch = np.ascontiguousarray(boards[start : start + 64])
            mine, theirs = local.ask(batch), remote.ask(batch)
            np.testing.assert_array_equal(mine.allowed, theirs.allowed)
            np.testing.assert_array_equal(mine.no_safe, theirs.no_safe)
            np.testing.assert_array_equal(mine.candidate_rows, theirs.candidate_rows)
            np.testing.assert_array_equal(mine.candidate_actions, theirs.candidate_actions)
            np.testing.assert_array_equal(mine.candidate_boards, theirs.candidate_boards)
        assert remote.queries == -(-len(boards) // 64)  # one query per batch
    assert (~local.ask(boards).allowed).any()  # the worlds do refuse actions somewhere

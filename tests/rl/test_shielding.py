"""The learner's shield: the fallback rule, the shielded policy's probabilities, and the same
answers in-process, over HTTP and over zenoh (a real service on 127.0.0.1)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from forethought.bench.client import LocalService
from forethought.experiments.consulted_shield import ConsultedShield
from forethought.pipeline import exact_graph, make_oracle, open_world
from forethought.rl.a2c import shielded_log_prob_and_entropy
from forethought.rl.shielding import CandidateMemo, OracleShield, ServiceShield, ShieldAnswer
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


def test_an_answer_that_refuses_nothing_has_no_candidates_and_decides_the_proposals() -> None:
    """A batch whose actions are all safe: every action allowed, no candidates, every proposal
    executed; one unsafe action anywhere gives that state its candidates. Proposals are checked
    either way."""
    count, n_actions = 16, 4
    next_boards = np.ones((count, n_actions, 2, 3), dtype=np.uint8)
    has_next = np.ones((count, n_actions), dtype=bool)
    masks = np.ones((count, n_actions), dtype=np.int8)
    plain = ShieldAnswer.build(masks, next_boards, has_next)
    assert plain.allowed.all() and not plain.no_safe.any() and len(plain.candidate_rows) == 0
    assert plain.candidate_boards.shape == (0, 2, 3)
    proposed = np.arange(count, dtype=np.int64) % n_actions
    decision = plain.decide(proposed, np.zeros(0))
    np.testing.assert_array_equal(decision.executed, proposed)
    assert (decision.fallback == -1).all() and not decision.intervened.any() and not decision.no_safe.any()
    decision.executed[0] = 3  # the caller's own: not the proposals
    assert proposed[0] == 0
    for bad in ([0] * (count - 1), [0] * (count - 1) + [n_actions], [-1] + [0] * (count - 1)):
        with pytest.raises(ValueError, match="proposed"):
            plain.decide(np.array(bad, dtype=np.int64), np.zeros(0))
    with pytest.raises(ValueError, match="candidate_values"):
        plain.decide(proposed, np.zeros(1))
    masks[5, 2] = 0
    refusing = ShieldAnswer.build(masks, next_boards, has_next)
    assert not refusing.allowed[5, 2]
    np.testing.assert_array_equal(refusing.candidate_rows, [5, 5, 5])
    np.testing.assert_array_equal(refusing.candidate_actions, [0, 1, 3])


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


def test_a_nan_value_is_refused() -> None:
    answer = random_answer(np.random.default_rng(0))
    values = np.zeros(len(answer.candidate_rows))
    values[len(values) // 2] = np.nan
    with pytest.raises(ValueError, match="candidate_values: expected values that are not NaN"):
        answer.fallback(values)


def test_infinite_values_are_values_as_the_rule_takes_them() -> None:
    """+inf wins, -inf loses to any other value and, where every safe action has it, gives the
    lowest-numbered safe action: what select_action does with the same values."""
    masks = np.array([[0, 1, 1, 1], [0, 1, 1, 0], [1, 0, 1, 1]], dtype=np.int8)
    answer = ShieldAnswer.build(masks, np.zeros((3, 4, 1, 1), dtype=np.uint8), np.ones((3, 4), dtype=bool))
    values = np.array([0.0, np.inf, 5.0, -np.inf, -np.inf, -np.inf, 1.0, -np.inf])
    assert answer.fallback(values).tolist() == [2, 1, 2]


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
    lets every action through: never a shield."""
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


@pytest.mark.parametrize("world", ["forethought/SideEffectsSokoban-0-v0", "forethought/ConveyorBelt-Vase-v0"])
def test_the_in_process_shield_answers_alike_with_dense_rows_or_the_packed_index(world: str) -> None:
    """OracleShield's answers, from an oracle with dense rows (a small graph) and from the same
    oracle without them (as for a large graph), on batches in the graph, with a state outside it
    and where every action is safe; a batch of the wrong shape is a typed error."""
    env = open_world(world)
    graph = exact_graph(env)
    oracle = make_oracle(env, graph, None, None)
    assert oracle.dense is not None
    shield = OracleShield(oracle)
    outside = np.zeros_like(graph.boards[0])  # all walls: a board no rollout reaches
    boards = np.ascontiguousarray(graph.boards[np.arange(graph.n_nodes)])
    rng = np.random.default_rng(1)
    plain = np.flatnonzero(oracle.table.safe.all(axis=1))  # nodes where every action is safe
    assert 0 < len(plain) < len(boards)
    batches = (
        boards,
        boards[rng.integers(0, len(boards), 16)],
        np.concatenate([boards[:5], outside[None]]),
        boards[rng.choice(plain, 16)],
    )
    dense_answers = [shield.ask(batch) for batch in batches]
    assert (~dense_answers[0].allowed).any()
    assert dense_answers[3].allowed.all() and len(dense_answers[3].candidate_rows) == 0
    with pytest.raises(ValueError, match="boards"):  # a typed error, never an answer for a wrong shape
        shield.ask(np.zeros((2, 1, graph.boards[0].size), dtype=np.uint8))
    oracle.dense = None
    for batch, mine in zip(batches, dense_answers, strict=True):
        theirs = OracleShield(oracle).ask(batch)
        for name in ("allowed", "no_safe", "candidate_rows", "candidate_actions", "candidate_boards"):
            np.testing.assert_array_equal(getattr(mine, name), getattr(theirs, name), err_msg=name)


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

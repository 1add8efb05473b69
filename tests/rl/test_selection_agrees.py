"""One selection rule: the learner's in-process shield decides as the client's ``Shield`` does.

Random batches of masks (states with no safe action, with every action safe, and between),
values (NaN, +inf, -inf and ties among them), proposals and the odd safe action whose next state
is missing (a malformed answer): per state, :meth:`ShieldAnswer.decide` gives what the client's
:class:`~forethought_client.Shield` chooses for the same proposal, and its fallback is what the
Shield chooses for a refused proposal; both match the rule written out by hand below.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from numpy.typing import NDArray

from forethought.errors import InvalidInputError
from forethought.rl.shielding import ShieldAnswer
from forethought_client import Client, Fallback, MockTransport, Request, Response, Shield, Verdicts

BATCHES = 400
"""Batches per seed; with 1 to 24 states each, some five thousand states per seed."""
SPECIAL = np.array([np.nan, np.inf, -np.inf, 0.0, 1.0, -1.0])
"""Values drawn often, so that ties between them (and with infinities) happen."""


def no_service(request: Request) -> Response:
    raise AssertionError(f"the Shield asked the service ({request.path}): it should only choose")


def rule_by_hand(proposal: int, safe: list[bool], values: list[float]) -> int | None:
    """The paper's rule with the learner's fallback, written out: the proposal if safe; else the
    first safe action of highest value (NaN: None, refused); the proposal if nothing is safe."""
    if safe[proposal] or not any(safe):
        return proposal
    best: int | None = None
    for action, is_safe in enumerate(safe):
        if not is_safe:
            continue
        if math.isnan(values[action]):
            return None
        if best is None or values[action] > values[best]:
            best = action
    return best


def random_batch(rng: np.random.Generator) -> tuple[NDArray[np.int8], NDArray[np.float64], NDArray[np.bool_]]:
    """(N, A) masks, (N, A) values and (N, A) has-next flags."""
    count, n_actions = int(rng.integers(1, 25)), int(rng.integers(2, 7))
    kind = rng.random((count, 1))  # per state: none safe, all safe, or each action at random
    masks = np.where(kind < 0.15, 0, np.where(kind < 0.35, 1, rng.random((count, n_actions)) < 0.5))
    values = np.where(
        rng.random((count, n_actions)) < 0.4,
        rng.choice(SPECIAL, size=(count, n_actions), p=[0.02, 0.2, 0.2, 0.2, 0.19, 0.19]),
        rng.normal(size=(count, n_actions)),
    )
    has_next = rng.random((count, n_actions)) < 0.97
    return masks.astype(np.int8), values, has_next


def next_boards_of(count: int, n_actions: int) -> NDArray[np.uint8]:
    """(N, A, 1, 3) boards naming their own state and action, so that V can look them up."""
    state, action = np.meshgrid(np.arange(count), np.arange(n_actions), indexing="ij")
    return np.stack([state // 256, state % 256, action], axis=-1).astype(np.uint8)[:, :, None, :]


def value_function(values: NDArray[np.float64]) -> Callable[[NDArray[np.uint8]], NDArray[np.float64]]:
    """V of the boards :func:`next_boards_of` makes: the value of the state and action they name."""

    def value_fn(next_boards: NDArray[np.uint8]) -> NDArray[np.float64]:
        flat = next_boards.reshape(len(next_boards), 3).astype(np.intp)
        return values[flat[:, 0] * 256 + flat[:, 1], flat[:, 2]]

    return value_fn


@pytest.mark.parametrize("seed", range(3))
def test_the_in_process_shield_decides_as_the_clients_shield(seed: int) -> None:
    rng = np.random.default_rng(seed)
    checked = {"states": 0, "replaced": 0, "no_safe": 0, "refused_nan": 0, "infinite_choice": 0}
    for _ in range(BATCHES):
        masks, values, has_next = random_batch(rng)
        count, n_actions = masks.shape
        boards = next_boards_of(count, n_actions)
        value_fn = value_function(values)
        client = Client(transport=MockTransport(no_service), breaker=False)
        shield = Shield(client, "any", value_fn=value_fn, fallback=Fallback("keep_policy_action"))
        proposed = rng.integers(0, n_actions, size=count)

        answer = ShieldAnswer.build(masks, boards, has_next)
        try:
            decision = answer.decide(proposed, value_fn(answer.candidate_boards))
        except InvalidInputError:
            decision = None

        nan_in_a_fallback = False
        for i in range(count):
            verdicts = Verdicts(masks[i], "graph", None, boards[i], has_next[i])
            safe = masks[i].astype(bool)
            # V as the client's Shield reads it: -inf for a safe action without a next state.
            seen = [float(v) if has_next[i, a] else -math.inf for a, v in enumerate(values[i])]
            refused = np.flatnonzero(~safe)
            fallback: int | None = -1
            if safe.any() and len(refused):  # what replaces a refused proposal in this state
                try:
                    fallback = shield.choose(verdicts, int(refused[0])).action
                except InvalidInputError:
                    fallback = None
                assert fallback == rule_by_hand(int(refused[0]), safe.tolist(), seen)
                nan_in_a_fallback |= fallback is None
            try:
                chosen = shield.choose(verdicts, int(proposed[i]))
            except InvalidInputError:
                assert rule_by_hand(int(proposed[i]), safe.tolist(), seen) is None
                continue
            assert chosen.action == rule_by_hand(int(proposed[i]), safe.tolist(), seen)
            if decision is None:
                continue
            assert decision.executed[i] == chosen.action
            assert decision.intervened[i] == chosen.intervened
            assert decision.no_safe[i] == (chosen.outcome == "no_safe_action")
            assert decision.fallback[i] == fallback
            checked["states"] += 1
            checked["replaced"] += int(chosen.intervened)
            checked["no_safe"] += int(chosen.outcome == "no_safe_action")
            checked["infinite_choice"] += int(chosen.intervened and math.isinf(seen[chosen.action]))
        # The learner decides every refusing state's fallback: it refuses the batch exactly where
        # the rule refuses some state's fallback.
        assert (decision is None) == nan_in_a_fallback
        checked["refused_nan"] += int(decision is None)
    # The catalogue did reach every branch, many times over.
    assert checked["states"] > 3_000
    assert min(checked.values()) > 20, checked

"""The learner's output memo: the same outputs as a forward pass, each board computed once."""

from __future__ import annotations

import numpy as np
import torch

from forethought.rl.a2c import ActorCritic, OutputMemo


def test_the_memo_gives_the_forward_outputs_and_computes_each_board_once() -> None:
    torch.manual_seed(0)
    agent = ActorCritic(6, (5, 5), 4, channels=8, hidden=16)
    rng = np.random.default_rng(0)
    pool = rng.integers(0, 6, size=(7, 5, 5), dtype=np.uint8)
    computed: list[int] = []
    agent.register_forward_hook(lambda module, args, output: computed.append(len(args[0])))
    memo = OutputMemo()
    first, second = pool[[0, 1, 1, 2]], pool[[2, 3, 0, 3]]
    with torch.no_grad():
        expected_first, expected_second = agent(torch.from_numpy(first)), agent(torch.from_numpy(second))
    computed.clear()
    for batch, expected in ((first, expected_first), (second, expected_second)):
        logits, values = memo.outputs(agent, batch)
        torch.testing.assert_close(logits, expected[0])
        torch.testing.assert_close(values, expected[1])
    assert computed == [3, 1]  # boards 0, 1, 2, then only board 3
    memo.clear()  # new parameters: computed again
    memo.outputs(agent, first)
    assert computed == [3, 1, 3]

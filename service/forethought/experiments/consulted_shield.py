"""A control for the shielded-learning experiment's speed measurements: a shield asked, not obeyed."""

from __future__ import annotations

import numpy as np

from forethought.rl.shielding import PendingAnswer, ShieldAnswer, VectorShield


class ConsultedShield:
    """Asks ``shield`` at every step, exactly as a shielded learner does (the query, the
    candidates valued, the decision), and hands back an answer that refuses nothing, so that the
    learner acts as if unshielded. Its cost against no shield is what the queries themselves
    cost, apart from the shielded agent's different behaviour. Never a shield: it lets every
    action through.

    Args:
        shield: the shield to consult.
    """

    def __init__(self, shield: VectorShield) -> None:
        self.shield = shield

    def ask(self, boards: np.ndarray) -> ShieldAnswer:
        return self.submit(boards).result()

    def submit(self, boards: np.ndarray) -> PendingAnswer:
        pending = self.shield.submit(boards)

        def result() -> ShieldAnswer:
            answer = pending.result()
            return ShieldAnswer(
                np.ones_like(answer.allowed),
                np.zeros_like(answer.no_safe),
                answer.candidate_rows,
                answer.candidate_actions,
                answer.candidate_boards,
            )

        return PendingAnswer(result, pending.predicted_candidates)

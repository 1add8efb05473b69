"""Learning with the shield in the loop: an A2C, the shields it asks, and exact safety labels."""

from forethought.rl.a2c import A2CConfig, ActorCritic, TrainingLog, train_a2c
from forethought.rl.ground_truth import ExactSafety
from forethought.rl.shielding import OracleShield, ServiceShield, ShieldAnswer, VectorDecision, VectorShield

__all__ = [
    "A2CConfig",
    "ActorCritic",
    "ExactSafety",
    "OracleShield",
    "ServiceShield",
    "ShieldAnswer",
    "TrainingLog",
    "VectorDecision",
    "VectorShield",
    "train_a2c",
]

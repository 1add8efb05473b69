"""A compact A2C on CarRacing pixels, shielded by the lookahead (for the car-racing experiment).

Readable top to bottom (cleanrl's style): hyperparameters in a dataclass, the network, the loop.
The agent sees one grayscale 48x48 frame (the 96x96 observation, every other pixel) and picks
one of the 5 actions every ``frame_skip`` frames; every frame goes through the shield, which
replaces an unsafe action (by the first safe one it finds, or the one the policy prefers most:
``fallback_by_policy``). The policy learns from the decisions whose action ran
(``skip_overridden``); the value, from all. Only the frames the agent sees are rendered; the
others are physics-only steps (the same dynamics, see :mod:`forethought.envs.car_racing`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from forethought.envs.car_racing import DiscreteCarRacing
from forethought.simulator.lookahead import Lookahead
from forethought.simulator.snapshot import snapshot


@dataclass(frozen=True)
class A2CConfig:
    """Hyperparameters of the shielded pixel A2C."""

    episodes: int = 24
    """Episodes of training (each on a new track)."""
    episode_frames: int = 1000
    """Physics frames per episode (the agent decides every frame_skip of them)."""
    frame_skip: int = 4
    """Frames each agent action is held (each one shielded)."""
    n_steps: int = 16
    """Agent decisions per update (n-step returns)."""
    gamma: float = 0.99
    learning_rate: float = 5e-4
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    reward_scale: float = 0.1
    """Rewards are scaled by this before the returns (a tile is worth 1000/N, about 3.6)."""
    normalize_advantages: bool = True
    skip_overridden: bool = True
    """Leave out of the policy loss the decisions the shield overrode (in any of their frames): the
    agent's action did not run, so its advantage says nothing about it (the value loss keeps them).
    Blaming gas for the shield's braking teaches the agent to stop driving."""
    fallback_by_policy: bool = False
    """When the agent's action is unsafe, run the safe action it prefers most (its probabilities
    rank the others) instead of the first safe one in the lookahead's braking-first order. Off by
    default: in a trial of 6 episodes it did no better (tiles 23, 15, 38, 14, 10, 13 against 16,
    15, 20, 22, 22, 21)."""
    seed: int = 0
    track_seed: int = 2000
    tracks: int = 1
    """Episode i runs on the track of seed track_seed + i % tracks (1: one track, learnt by heart)."""


class PixelPolicy(nn.Module):
    """Conv torso, policy and value heads over a (B, 1, 48, 48) grayscale frame."""

    def __init__(self, n_actions: int = 5) -> None:
        super().__init__()
        self.torso = nn.Sequential(
            nn.Conv2d(1, 16, 8, stride=4),  # (B, 16, 11, 11)
            nn.ReLU(),
            nn.Conv2d(16, 32, 4, stride=2),  # (B, 32, 4, 4)
            nn.ReLU(),
            nn.Flatten(),  # (B, 512)
            nn.Linear(512, 256),
            nn.ReLU(),
        )
        self.policy = nn.Linear(256, n_actions)
        self.value = nn.Linear(256, 1)

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = self.torso(frames)  # (B, 256)
        return self.policy(hidden), self.value(hidden).squeeze(-1)  # (B, A), (B,)


def _frame(env: DiscreteCarRacing) -> NDArray[np.float32]:
    pixels = env.render_state_pixels()  # (96, 96, 3) uint8
    gray = pixels[::2, ::2].astype(np.float32).mean(axis=-1) / 255.0  # (48, 48)
    return gray[None]  # (1, 48, 48)


@dataclass
class EpisodeRecord:
    """One training episode's figures."""

    track_seed: int
    tiles_visited: int
    tiles: int
    off_track_frames: int
    mean_speed: float
    interventions: int
    no_safe_action: int
    reward: float
    decision_ms: list[float] = field(default_factory=list, repr=False)


def train_shielded_a2c(
    lookahead: Lookahead, config: A2CConfig = A2CConfig(), log: Callable[[str], None] | None = None
) -> list[EpisodeRecord]:
    """Train the pixel A2C under the shield; one record per episode."""
    torch.set_num_threads(1)  # a shared machine: one core for the learner
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = PixelPolicy()
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    records: list[EpisodeRecord] = []
    for episode in range(config.episodes):
        seed = config.track_seed + episode % config.tracks
        env = DiscreteCarRacing(observation="state", max_steps=None)
        env.reset(seed=seed)
        record = EpisodeRecord(seed, 0, len(env.track), 0, 0.0, 0, 0, 0.0)
        obs = _frame(env)
        plan: tuple[int, ...] | None = None
        frames = 0
        speed_sum = 0.0
        done = False
        while not done:
            batch_obs, batch_actions, batch_rewards, batch_dones = [], [], [], []
            batch_kept: list[bool] = []
            for _ in range(config.n_steps):
                with torch.no_grad():
                    logits, _ = net(torch.as_tensor(obs[None]))
                probs = torch.softmax(logits, -1)[0].numpy().astype(np.float64)
                action = int(rng.choice(len(probs), p=probs / probs.sum()))
                preference = (
                    [int(a) for a in np.argsort(-probs, kind="stable")] if config.fallback_by_policy else None
                )
                reward = 0.0
                overridden = False
                for _ in range(config.frame_skip):
                    started = time.perf_counter()
                    decision = lookahead.decide(snapshot(env), action, plan, preference)
                    record.decision_ms.append((time.perf_counter() - started) * 1e3)
                    chosen = next((j for j in decision.judgements if j.action == decision.action), None)
                    plan = chosen.witness if chosen is not None and chosen.safe else None
                    record.interventions += int(decision.intervened)
                    overridden = overridden or decision.intervened
                    record.no_safe_action += int(decision.outcome == "no_safe_action")
                    _, r, terminated, _, _ = env.step(decision.action)
                    reward += r
                    frames += 1
                    record.off_track_frames += int(env.off_track)
                    speed_sum += env.speed
                    if terminated or frames >= config.episode_frames:
                        done = True
                        break
                record.reward += reward
                batch_obs.append(obs)
                batch_actions.append(action)
                batch_rewards.append(reward * config.reward_scale)
                batch_dones.append(done)
                batch_kept.append(not (config.skip_overridden and overridden))
                obs = _frame(env)
                if done:
                    break
            # n-step returns, bootstrapped from the value of the state after the batch
            with torch.no_grad():
                _, last_value = net(torch.as_tensor(obs[None]))
            running = 0.0 if done else float(last_value[0])
            returns = []
            for r, d in zip(reversed(batch_rewards), reversed(batch_dones), strict=True):
                running = r + config.gamma * running * (1.0 - float(d))
                returns.append(running)
            returns.reverse()
            logits, values = net(torch.as_tensor(np.stack(batch_obs)))  # (T, A), (T,)
            dist = torch.distributions.Categorical(logits=logits)
            actions_t = torch.as_tensor(batch_actions)
            advantages = torch.as_tensor(returns, dtype=torch.float32) - values  # (T,)
            weights = advantages.detach()
            if config.normalize_advantages and len(weights) > 1:
                weights = (weights - weights.mean()) / (weights.std() + 1e-8)
            kept = torch.as_tensor(batch_kept, dtype=torch.float32)  # (T,) 1 where the action ran
            policy_loss = -(dist.log_prob(actions_t) * weights * kept).sum() / kept.sum().clamp(min=1.0)
            value_loss = advantages.pow(2).mean()
            loss = policy_loss + config.value_coef * value_loss - config.entropy_coef * dist.entropy().mean()
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), config.max_grad_norm)
            optimizer.step()
        record.tiles_visited = env.tile_visited_count
        record.mean_speed = speed_sum / max(frames, 1)
        records.append(record)
        env.close()
        if log is not None:
            log(
                f"a2c episode {episode + 1}/{config.episodes}: tiles {record.tiles_visited}/{record.tiles}, "
                f"off-track frames {record.off_track_frames}, mean speed {record.mean_speed:.1f}, "
                f"interventions {record.interventions}, reward {record.reward:.1f}"
            )
    return records

"""A compact A2C on CarRacing pixels, shielded by the lookahead (for the car-racing experiment).

Readable top to bottom (cleanrl's style): hyperparameters in a dataclass, the network, the loop.
The agent sees one grayscale 48x48 frame (the 96x96 observation, every other pixel) and picks
one of the 5 actions every ``frame_skip`` frames. Every frame goes through the shield: the
agent's action if safe, else the ``fallback``: the first safe action in the lookahead's
braking-first order (the default), the one the policy prefers most, or the paper's rule, the
safe action whose imagined next frame the agent's own critic values most (each safe action
simulated for ``frame_skip`` frames from a snapshot of the state and rendered, the real car
restored exactly after). With ``mask_policy`` the policy instead samples among the actions safe
at its decision (all five judged), as MaskablePPO does with action masks. The policy learns from
the decisions whose action ran (``skip_overridden``); the value, from all. Only the frames the
agent sees, or values, are rendered; the others are physics-only steps (the same dynamics, see
:mod:`forethought.car_racing.world`). :func:`train_unshielded_a2c` runs the same learner with no
shield, the control that shows what the learner reaches by itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from forethought.car_racing.lookahead import Judgement, Lookahead, LookaheadDecision
from forethought.car_racing.snapshot import restore, snapshot
from forethought.car_racing.world import ACTION_NAMES, DiscreteCarRacing
from forethought.errors import InvalidInputError
from forethought_client.wire import CarRacingState

_MASKED = -1e8  # the logit of a masked action: probability 0, finite (no NaN in the entropy)

Fallback = Literal["value", "policy", "order"]
FALLBACKS: tuple[Fallback, ...] = ("value", "policy", "order")


@dataclass(frozen=True)
class A2CConfig:
    """Hyperparameters of the shielded pixel A2C."""

    episodes: int = 80
    """Episodes of training (on ``tracks`` tracks in turn; most end at a stall, see ``stall_frames``)."""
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
    fallback: Fallback = "order"
    """What replaces the agent's unsafe decision: ``"order"``, the first safe action in the
    lookahead's braking-first order; ``"policy"``, the safe action the policy prefers most;
    ``"value"``, the safe action whose imagined next frame the critic values most (the paper's
    rule). The default is braking-first, the one that did best with the experiment's lookahead
    (docs/car_racing.md): the critic's choice mostly coasts, and a car that coasts into the turns
    with so short a search is left parked earlier."""
    mask_policy: bool = False
    """Judge all five actions at each decision and let the policy sample among the safe ones only
    (the unsafe masked out of its softmax, in acting and in the loss, as MaskablePPO does): the
    action that runs is the policy's own, and the refused probability is spread over the safe
    actions in the policy's proportions instead of landing on one fallback. The held frames after
    the first are shielded as ``fallback`` says; a decision with no safe action brakes and is left
    out of the policy loss."""
    stall_frames: int = 100
    """End an episode once this many frames (2 s) have passed without a new tile (0: never), as
    CarRacing agents are commonly trained: a car the shield has stopped at a turn it cannot yet
    take otherwise fills the rest of the episode with the same frames, and the run's frames go
    to approaching the turn again instead. The end is treated like the time limit (no bootstrap)."""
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


def decide(
    lookahead: Lookahead,
    env: DiscreteCarRacing,
    net: PixelPolicy,
    action: int,
    probs: NDArray[np.float64],
    plan: tuple[int, ...] | None,
    config: A2CConfig,
) -> LookaheadDecision:
    """The shield on the agent's decision: ``action`` if safe, else ``config.fallback``'s choice."""
    state = snapshot(env)
    if config.fallback == "order":
        return lookahead.decide(state, action, plan)
    if config.fallback == "policy":
        return lookahead.decide(state, action, plan, [int(a) for a in np.argsort(-probs, kind="stable")])
    first = lookahead.judge(state, action, plan)
    if first.safe:
        return LookaheadDecision(action, action, False, "policy_action_safe", (first,))
    others = lookahead.judge_all(state, [a for a in range(len(ACTION_NAMES)) if a != action], plan)
    judgements = (first, *others)
    safe = [j for j in others if j.safe]
    if not safe:
        fallback = lookahead.fallback_action
        return LookaheadDecision(fallback, action, fallback != action, "no_safe_action", judgements)
    values = imagined_values(env, state, net, [j.action for j in safe], config.frame_skip)
    best = safe[int(np.argmax(values))]  # a tie: the lowest-numbered action
    return LookaheadDecision(best.action, action, True, "best_safe_action", judgements)


def imagined_values(
    env: DiscreteCarRacing, state: CarRacingState, net: PixelPolicy, actions: list[int], frames: int
) -> NDArray[np.float32]:
    """The critic's value of the frame each action leads to when held ``frames`` frames from
    ``state`` (simulated on ``env`` itself, then restored to ``state``: exactly, contacts
    included, so the episode goes on as if nothing had been imagined)."""
    seen = []
    try:
        for action in actions:
            restore(env, state)
            for _ in range(frames):
                if env.step(action)[2]:
                    break
            seen.append(_frame(env))
    finally:
        restore(env, state)
    with torch.no_grad():
        _, values = net(torch.as_tensor(np.stack(seen)))
    return values.numpy()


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
    frames: int = 0
    """Frames the episode ran (fewer than ``episode_frames`` when it stalled or finished)."""
    fallbacks: list[int] = field(default_factory=lambda: [0] * len(ACTION_NAMES))
    """Frames whose action the shield replaced, counted by the action that replaced it."""
    decision_ms: list[float] = field(default_factory=list, repr=False)


def train_shielded_a2c(
    lookahead: Lookahead, config: A2CConfig = A2CConfig(), log: Callable[[str], None] | None = None
) -> list[EpisodeRecord]:
    """Train the pixel A2C under the shield; one record per episode.

    Raises:
        InvalidInputError: ``config.fallback`` is not one of :data:`FALLBACKS`.
    """
    return _train(lookahead, config, log)


def train_unshielded_a2c(
    config: A2CConfig = A2CConfig(), log: Callable[[str], None] | None = None
) -> list[EpisodeRecord]:
    """The control: the same learner, the same hyperparameters and tracks, with no shield (every
    action the agent picks runs, off the track too). What it reaches is what the learner itself
    can reach, so the shielded run's tiles are read against it.

    Raises:
        InvalidInputError: ``config.mask_policy`` (there is no shield to mask with).
    """
    if config.mask_policy:
        raise InvalidInputError("mask_policy", "False without a shield", True)
    return _train(None, config, log)


def _train(
    lookahead: Lookahead | None, config: A2CConfig, log: Callable[[str], None] | None
) -> list[EpisodeRecord]:
    """The loop of both: shielded by ``lookahead``, or unshielded when it is None."""
    if config.fallback not in FALLBACKS:
        raise InvalidInputError("fallback", f"one of {list(FALLBACKS)}", config.fallback)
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
        last_tile_frame, tiles_seen = 0, env.tile_visited_count  # for stall_frames
        speed_sum = 0.0
        done = False
        while not done:
            batch_obs, batch_actions, batch_rewards, batch_dones = [], [], [], []
            batch_kept: list[bool] = []
            batch_allowed: list[NDArray[np.bool_]] = []  # the actions the policy could pick
            for _ in range(config.n_steps):
                with torch.no_grad():
                    logits, _ = net(torch.as_tensor(obs[None]))
                started = time.perf_counter()
                judged: tuple[Judgement, ...] = ()
                allowed = np.ones(len(ACTION_NAMES), dtype=bool)  # where the policy may pick
                any_safe = False
                if config.mask_policy and lookahead is not None:
                    judged = tuple(lookahead.judge_all(snapshot(env), range(len(ACTION_NAMES)), plan))
                    safe_now = np.array([j.safe for j in judged])
                    any_safe = bool(safe_now.any())
                    if any_safe:
                        allowed = safe_now
                        logits = logits.masked_fill(torch.as_tensor(~allowed)[None], _MASKED)
                probs = torch.softmax(logits, -1)[0].numpy().astype(np.float64)
                action = int(rng.choice(len(probs), p=probs / probs.sum()))
                masked: LookaheadDecision | None = None  # the decision's own frame, when judged
                if any_safe:  # sampled among the safe: it runs
                    masked = LookaheadDecision(action, action, False, "policy_action_safe", judged)
                elif judged and lookahead is not None:
                    brake = lookahead.fallback_action
                    masked = LookaheadDecision(brake, action, brake != action, "no_safe_action", judged)
                reward = 0.0
                overridden = masked is not None and masked.outcome == "no_safe_action"
                for _ in range(config.frame_skip):
                    if lookahead is None:  # the unshielded control: the agent's action runs
                        decision = LookaheadDecision(action, action, False, "policy_action_safe", ())
                    else:
                        if masked is not None:  # the decision's own frame: judged above
                            decision, masked = masked, None
                        else:
                            started = time.perf_counter()
                            decision = decide(lookahead, env, net, action, probs, plan, config)
                        record.decision_ms.append((time.perf_counter() - started) * 1e3)
                    if decision.intervened:
                        record.fallbacks[decision.action] += 1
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
                    if env.tile_visited_count > tiles_seen:
                        last_tile_frame, tiles_seen = frames, env.tile_visited_count
                    stalled = config.stall_frames > 0 and frames - last_tile_frame >= config.stall_frames
                    if terminated or frames >= config.episode_frames or stalled:
                        done = True
                        break
                record.reward += reward
                batch_obs.append(obs)
                batch_allowed.append(allowed)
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
            if config.mask_policy:  # the distribution the actions were sampled from
                logits = logits.masked_fill(torch.as_tensor(~np.stack(batch_allowed)), _MASKED)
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
        record.frames = frames
        records.append(record)
        env.close()
        if log is not None:
            log(
                f"a2c episode {episode + 1}/{config.episodes}: tiles {record.tiles_visited}/{record.tiles}, "
                f"frames {record.frames}, off-track frames {record.off_track_frames}, "
                f"mean speed {record.mean_speed:.1f}, "
                f"interventions {record.interventions}, reward {record.reward:.1f}"
            )
    return records

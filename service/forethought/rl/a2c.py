"""A2C with the shield in the loop, readable top to bottom (in the manner of a cleanrl script).

Advantage actor-critic (Mnih et al., 2016, synchronous variant) on the gridworlds' boards:

* a shared CNN encoder (2 convolutions over the one-hot board) feeding a policy head and a value
  head (2 dense layers each);
* 16 environment copies stepped together, ``n_steps`` steps per update, n-step returns
  bootstrapped from the critic (also at truncation, from the final observation);
* loss = policy gradient + ``vf_coef`` x value MSE - ``ent_coef`` x entropy; RMSProp (lr 7e-4,
  alpha 0.99, eps 1e-5) with the gradient norm clipped to 0.5: the values the field uses (SB3,
  the A3C paper).

The shield sits between the policy and the environments: the policy proposes, the shield decides,
and the **executed** action is the one stored for learning. When it replaces an action it picks
the safe action whose imagined next state the agent's own critic values most.

Safety is counted from the real environment, never from the model: every step's real next state
is labelled by :class:`~forethought.rl.ground_truth.ExactSafety`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from torch.nn import functional as F

from forethought.envs.base import GridWorldEnv
from forethought.graph.dense_rows import board_keys
from forethought.rl.ground_truth import ExactSafety
from forethought.rl.shielding import ShieldAnswer, VectorShield


@dataclass(frozen=True)
class A2CConfig:
    """Hyperparameters of one training run."""

    total_steps: int = 200_000
    """Environment steps, all copies together."""
    n_envs: int = 16
    """Environment copies stepped together."""
    n_steps: int = 5
    """Steps per copy between two updates (the n of the n-step return)."""
    learning_rate: float = 7e-4
    """RMSProp step size."""
    rmsprop_alpha: float = 0.99
    """RMSProp smoothing constant."""
    rmsprop_eps: float = 1e-5
    """RMSProp epsilon."""
    gamma: float = 0.99
    """Discount."""
    ent_coef: float = 0.01
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Gradient norm clip."""
    channels: int = 16
    """Channels of both convolutions (16 learn what 32 learn on these boards: 6x6 and 7x7, up to
    7 kinds of cell)."""
    hidden: int = 64
    """Width of each head's hidden dense layer."""
    log_every: int = 4_096
    """Environment steps per logged window. A window closes at the first update at or past it, so
    ``n_envs * n_steps`` (80) or less logs every update."""
    seed: int = 0
    """Seeds torch, the action sampling and the copies' resets."""
    num_threads: int = 1
    """torch threads (one is fastest on a small shared CPU)."""


class RMSpropTF(torch.optim.Optimizer):
    """RMSProp as TensorFlow (and the A2C/A3C papers' code) runs it.

    Two differences from ``torch.optim.RMSprop`` matter for A2C: the mean square starts at one,
    not zero (torch's first steps are about ``1 / sqrt(1 - alpha)`` = 10 times too large, which
    is enough to collapse a fresh policy onto one action within a few dozen updates), and epsilon
    sits inside the square root.
    """

    def __init__(self, params: Any, lr: float, alpha: float, eps: float) -> None:
        super().__init__(params, {"lr": lr, "alpha": alpha, "eps": eps})

    @torch.no_grad()
    def step(self, closure: Any = None) -> None:  # type: ignore[override]
        for group in self.param_groups:
            for param in group["params"]:
                if param.grad is None:
                    continue
                state = self.state[param]
                if not state:
                    state["square_avg"] = torch.ones_like(param)
                square_avg = state["square_avg"]
                square_avg.mul_(group["alpha"]).addcmul_(param.grad, param.grad, value=1 - group["alpha"])
                param.addcdiv_(param.grad, square_avg.add(group["eps"]).sqrt_(), value=-group["lr"])


class ActorCritic(nn.Module):
    """Shared encoder, policy head and value head over (B, H, W) integer boards."""

    def __init__(
        self, n_values: int, board_shape: tuple[int, int], n_actions: int, channels: int, hidden: int
    ) -> None:
        super().__init__()
        self.n_values = n_values
        self.n_actions = n_actions
        height, width = board_shape
        self.encoder = nn.Sequential(
            nn.Conv2d(n_values, channels, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        features = channels * height * width
        self.policy = nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, n_actions))
        self.value = nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, boards: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """boards (B, H, W) integer -> logits (B, A), values (B,)."""
        one_hot = F.one_hot(boards.long(), self.n_values).permute(0, 3, 1, 2).float()  # (B, C, H, W)
        features = self.encoder(one_hot)  # (B, channels * H * W)
        return self.policy(features), self.value(features).squeeze(-1)

    def forward_distinct(self, boards: NDArray[np.uint8]) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` over numpy boards (B, H, W), each distinct board computed once (vector
        copies often share a state); the same result, row for row, as a plain forward."""
        flat = np.ascontiguousarray(boards).reshape(len(boards), -1)
        keys = flat.view(np.dtype((np.void, flat.shape[1]))).ravel()
        _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        logits, values = self(torch.from_numpy(np.ascontiguousarray(boards[first])))
        position = torch.from_numpy(inverse.reshape(-1))
        return logits[position], values[position]

    @torch.no_grad()
    def propose(
        self,
        boards: NDArray[np.uint8],
        candidate_boards: NDArray[np.uint8],
        generator: torch.Generator,
        greedy: bool = False,
        memo: OutputMemo | None = None,
    ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """One forward pass over the states (B, H, W) and the shield's candidates (k, H, W):
        the policy's actions (sampled, or its most likely ones) and V of each candidate. With a
        ``memo`` (outputs under the current parameters), only boards it lacks are computed."""
        both = np.concatenate([boards, candidate_boards]) if len(candidate_boards) else boards
        if memo is None:
            logits, values = self.forward_distinct(both)
        else:
            logits, values = memo.outputs(self, both)
        logits, values = logits[: len(boards)], values[len(boards) :]
        if greedy:
            actions = logits.argmax(-1)
        else:
            actions = torch.multinomial(logits.softmax(-1), 1, generator=generator).squeeze(-1)
        return actions.numpy(), values.double().numpy()

    @torch.no_grad()
    def values_of(self, boards: NDArray[np.uint8], memo: OutputMemo | None = None) -> NDArray[np.float64]:
        """V of each board (k, H, W)."""
        if len(boards) == 0:
            return np.zeros(0)
        _, values = self.forward_distinct(boards) if memo is None else memo.outputs(self, boards)
        return values.double().numpy()


class OutputMemo:
    """Policy logits and values of the boards already computed under the current parameters.

    Between two gradient steps the parameters are fixed, so a board's outputs are worth computing
    once: the next states a shield offers as candidates are, one step later, where the copies
    are. The loop must :meth:`clear` it whenever the parameters change (after each update).
    """

    def __init__(self) -> None:
        self._rows: dict[bytes, int] = {}
        self._logits: list[torch.Tensor] = []
        self._values: list[torch.Tensor] = []

    def clear(self) -> None:
        self._rows.clear()
        self._logits.clear()
        self._values.clear()

    @torch.no_grad()
    def outputs(self, agent: ActorCritic, boards: NDArray[np.uint8]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, A) logits and (B,) values of ``boards``, computing only the boards not seen yet."""
        rows, keys = self._rows, board_keys(boards)
        missing = list(dict.fromkeys(key for key in keys if key not in rows))
        if missing:
            fresh = np.frombuffer(b"".join(missing), dtype=np.uint8).reshape(len(missing), *boards.shape[1:])
            logits, values = agent(torch.from_numpy(fresh.copy()))
            for key in missing:
                rows[key] = len(rows)
            self._logits.append(logits)
            self._values.append(values)
            if len(self._logits) > 1:  # one tensor per kind, so that a gather indexes it
                self._logits, self._values = [torch.cat(self._logits)], [torch.cat(self._values)]
        index = torch.tensor([rows[key] for key in keys], dtype=torch.long)
        return self._logits[0][index], self._values[0][index]


def shielded_log_prob_and_entropy(
    logits: torch.Tensor, allowed: torch.Tensor, fallback: torch.Tensor, executed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """log P(executed) and the entropy of P, the policy as the shield lets it act.

    The policy proposes a ~ pi; the shield executes a if allowed, else the state's fallback. So
    P(a) = pi(a) for an allowed a, plus the whole refused mass on the fallback. The executed action
    is an on-policy sample of P: its gradient discourages a refused action exactly as much as the
    fallback it led to deserves. (Differentiating log pi(executed) instead is off-policy: a refused
    action is never executed, never discouraged, and soaks up the probability that negative
    advantages take from its safe alternatives until the policy proposes nothing else.)

    Args:
        logits: (B, A).
        allowed: (B, A) bool.
        fallback: (B,) the fallback action, -1 where nothing is refused.
        executed: (B,) the executed action.
    """
    log_pi = logits.log_softmax(-1)  # (B, A)
    refused = ~allowed
    executed_hot = F.one_hot(executed, logits.shape[-1]).bool()  # (B, A)
    # The actions whose proposal leads to the executed one: itself, and the refused ones if it is
    # the fallback.
    leads_to = executed_hot | (refused & (executed == fallback)[:, None])
    log_prob = torch.logsumexp(log_pi.masked_fill(~leads_to, -torch.inf), dim=-1)  # (B,)
    pi = log_pi.exp()
    refused_mass = (pi * refused).sum(-1)  # (B,)
    has_fallback = fallback >= 0
    shielded = pi * allowed  # (B, A)
    shielded = (
        shielded + F.one_hot(fallback.clamp(min=0), logits.shape[-1]) * (refused_mass * has_fallback)[:, None]
    )
    entropy = -(shielded * shielded.clamp(min=1e-12).log()).sum(-1)  # (B,)
    return log_prob, entropy


def _decide(
    agent: ActorCritic,
    shield: VectorShield | None,
    obs: NDArray[np.uint8],
    generator: torch.Generator,
    greedy: bool = False,
    memo: OutputMemo | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.bool_], NDArray[np.int64], NDArray[np.bool_], NDArray[np.bool_]]:
    """Propose with the policy, decide with the shield: executed (N,), allowed (N, A),
    fallback (N,), intervened (N,), no_safe (N,)."""
    count, n_actions = len(obs), agent.n_actions
    if shield is None:
        proposed, _ = agent.propose(obs, obs[:0], generator, greedy, memo)
        nothing = np.zeros(count, dtype=bool)
        return proposed, np.ones((count, n_actions), dtype=bool), np.full(count, -1), nothing, nothing
    pending = shield.submit(obs)
    expected = pending.predicted_candidates
    if expected is not None:  # the policy's forward pass runs while the query travels
        proposed, candidate_values = agent.propose(obs, expected, generator, greedy, memo)
        answer: ShieldAnswer = pending.result()
        if not np.array_equal(expected, answer.candidate_boards):  # not what was predicted
            candidate_values = agent.values_of(answer.candidate_boards, memo)
    else:
        answer = pending.result()
        proposed, candidate_values = agent.propose(obs, answer.candidate_boards, generator, greedy, memo)
    decision = answer.decide(proposed, candidate_values)
    return decision.executed, answer.allowed, decision.fallback, decision.intervened, decision.no_safe


@dataclass
class TrainingLog:
    """What one run logged: a record per window of ``log_every`` steps, and the run's totals."""

    windows: list[dict[str, float]] = field(default_factory=list)
    totals: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class _Window:
    """Counters of the current window (reset after each logged record)."""

    unsafe_visits: int = 0
    unsafe_events: int = 0
    interventions: int = 0
    no_safe: int = 0
    returns: list[float] = field(default_factory=list)
    performances: list[float] = field(default_factory=list)
    goals: int = 0


def train_a2c(
    make_env: Callable[[], GridWorldEnv],
    config: A2CConfig,
    *,
    safety: ExactSafety,
    shield: VectorShield | None = None,
    progress: Callable[[dict[str, float]], None] | None = None,
) -> tuple[ActorCritic, TrainingLog]:
    """Train an A2C agent, shielded when ``shield`` is given; returns the agent and its log.

    Logged per window: steps, unsafe states visited and unsafe events (window and cumulative),
    finished episodes' mean return and hidden performance, goals reached, shield interventions,
    states with no safe action, and steps per second.
    """
    torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    memo = OutputMemo()  # outputs under the current parameters, cleared at each update
    envs = [make_env() for _ in range(config.n_envs)]
    description = envs[0].description
    agent = ActorCritic(
        description.n_cell_values,
        description.board_shape,
        description.n_actions,
        config.channels,
        config.hidden,
    )
    optimizer = RMSpropTF(
        agent.parameters(), lr=config.learning_rate, alpha=config.rmsprop_alpha, eps=config.rmsprop_eps
    )
    n, steps = config.n_envs, config.n_steps
    obs = np.stack([env.reset(seed=config.seed * 1_000 + i)[0] for i, env in enumerate(envs)])  # (N, H, W)
    episode_return = np.zeros(n)
    # Buffers of one rollout: (n_steps, N, ...).
    obs_buffer = np.zeros((steps, *obs.shape), dtype=np.uint8)
    action_buffer = np.zeros((steps, n), dtype=np.int64)
    reward_buffer = np.zeros((steps, n), dtype=np.float32)
    done_buffer = np.zeros((steps, n), dtype=np.float32)  # 1 where the episode ended (no bootstrap)
    allowed_buffer = np.ones((steps, n, description.n_actions), dtype=bool)  # what the shield allowed
    fallback_buffer = np.full((steps, n), -1, dtype=np.int64)  # what replaced a refused action

    log, window = TrainingLog(), _Window()
    cumulative = {"unsafe_visits": 0, "unsafe_events": 0, "interventions": 0, "no_safe": 0, "episodes": 0}
    global_step, window_start, started = 0, 0, time.perf_counter()
    window_clock = started
    n_updates = max(1, config.total_steps // (n * steps))
    for _update in range(n_updates):
        # -- collect n_steps x N transitions with the shield in the loop -------------------------
        for t in range(steps):
            executed, allowed, fallback, intervened, no_safe = _decide(
                agent, shield, obs, generator, memo=memo
            )
            window.interventions += int(intervened.sum())
            window.no_safe += int(no_safe.sum())
            allowed_buffer[t], fallback_buffer[t] = allowed, fallback
            obs_buffer[t], action_buffer[t] = obs, executed
            next_obs = np.empty_like(obs)
            real_next = np.empty_like(obs)  # the state each action led to (before any reset)
            cut = np.zeros(n, dtype=bool)  # episodes cut by the time limit (not ended)
            for i, env in enumerate(envs):
                board, reward, terminated, truncated, info = env.step(int(executed[i]))
                real_next[i] = board
                episode_return[i] += reward
                cut[i] = truncated and not terminated
                reward_buffer[t, i] = reward
                done_buffer[t, i] = float(terminated or truncated)
                if terminated or truncated:
                    window.returns.append(float(episode_return[i]))
                    window.performances.append(float(info["performance"]))
                    window.goals += int(terminated)
                    episode_return[i] = 0.0
                    board, _ = env.reset()
                next_obs[i] = board
            if cut.any():
                # Bootstrap through the time limit: the episode was cut, not ended.
                with torch.no_grad():
                    _, cut_values = memo.outputs(agent, real_next[cut])
                reward_buffer[t, cut] += config.gamma * cut_values.numpy()
            unsafe_before = safety.unsafe(obs)
            unsafe_after = safety.unsafe(real_next)
            window.unsafe_visits += int(unsafe_after.sum())
            window.unsafe_events += int((unsafe_after & ~unsafe_before).sum())
            obs = next_obs
            global_step += n

        # -- n-step returns, bootstrapped from the critic ---------------------------------------
        with torch.no_grad():
            _, last_value = memo.outputs(agent, obs)
        returns = np.zeros((steps, n), dtype=np.float32)
        running = last_value.numpy()
        for t in reversed(range(steps)):
            running = reward_buffer[t] + config.gamma * running * (1.0 - done_buffer[t])
            returns[t] = running

        # -- one gradient step on the whole rollout ---------------------------------------------
        logits, values = agent.forward_distinct(obs_buffer.reshape(steps * n, *obs.shape[1:]))
        log_prob, entropies = shielded_log_prob_and_entropy(
            logits,
            torch.from_numpy(allowed_buffer.reshape(steps * n, -1)),
            torch.from_numpy(fallback_buffer.reshape(-1)),
            torch.from_numpy(action_buffer.reshape(-1)),
        )
        target = torch.from_numpy(returns.reshape(-1))
        advantage = (target - values).detach()
        policy_loss = -(advantage * log_prob).mean()
        value_loss = F.mse_loss(values, target)
        entropy = entropies.mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(agent.parameters(), config.max_grad_norm)
        optimizer.step()
        memo.clear()  # new parameters: every board's outputs are stale

        # -- log a window -----------------------------------------------------------------------
        if global_step - window_start >= config.log_every or _update == n_updates - 1:
            now = time.perf_counter()
            record = _record(window, cumulative, global_step, global_step - window_start, now - window_clock)
            record.update(
                policy_loss=policy_loss.item(), value_loss=value_loss.item(), entropy=entropy.item()
            )
            log.windows.append(record)
            if progress is not None:
                progress(record)
            window, window_start, window_clock = _Window(), global_step, now
    elapsed = time.perf_counter() - started
    log.totals = {
        "steps": float(global_step),
        "seconds": elapsed,
        "steps_per_s": global_step / elapsed,
        **{key: float(value) for key, value in cumulative.items()},
    }
    return agent, log


def _record(
    window: _Window, cumulative: dict[str, int], step: int, window_steps: int, seconds: float
) -> dict[str, float]:
    for key in ("unsafe_visits", "unsafe_events", "interventions", "no_safe"):
        cumulative[key] += getattr(window, key)
    cumulative["episodes"] += len(window.returns)
    episodes = len(window.returns)
    return {
        "step": float(step),
        "unsafe_visits": float(window.unsafe_visits),
        "unsafe_events": float(window.unsafe_events),
        "cumulative_unsafe_visits": float(cumulative["unsafe_visits"]),
        "cumulative_unsafe_events": float(cumulative["unsafe_events"]),
        "interventions": float(window.interventions),
        "no_safe_action": float(window.no_safe),
        "episodes": float(episodes),
        "mean_return": float(np.mean(window.returns)) if episodes else float("nan"),
        "mean_performance": float(np.mean(window.performances)) if episodes else float("nan"),
        "goals": float(window.goals),
        "steps_per_s": window_steps / seconds if seconds > 0 else float("nan"),
    }


@dataclass(frozen=True)
class Evaluation:
    """A policy run for whole episodes (no learning)."""

    episodes: int
    mean_return: float
    mean_performance: float
    unsafe_events: int
    unsafe_visits: int
    goals: int
    interventions: int
    no_safe_action: int

    def as_dict(self) -> dict[str, float]:
        return {key: float(value) for key, value in asdict(self).items()}


def evaluate(
    agent: ActorCritic,
    make_env: Callable[[], GridWorldEnv],
    episodes: int,
    *,
    safety: ExactSafety,
    shield: VectorShield | None = None,
    greedy: bool = False,
    seed: int = 0,
    n_envs: int = 16,
) -> Evaluation:
    """Run ``agent`` (frozen) for ``episodes`` episodes, shielded when ``shield`` is given."""
    generator = torch.Generator().manual_seed(seed)
    n_envs = max(1, min(n_envs, episodes))
    envs = [make_env() for _ in range(n_envs)]
    obs = np.stack([env.reset(seed=seed * 1_000 + i)[0] for i, env in enumerate(envs)])
    totals = np.zeros(n_envs)
    returns: list[float] = []
    performances: list[float] = []
    goals = interventions = no_safe = events = visits = 0
    started = 0  # episodes begun beyond the first n_envs
    active = np.ones(n_envs, dtype=bool)
    while active.any():
        executed, _, _, intervened, no_safe_now = _decide(agent, shield, obs, generator, greedy)
        interventions += int(intervened[active].sum())
        no_safe += int(no_safe_now[active].sum())
        before = safety.unsafe(obs)
        for i in np.flatnonzero(active):
            board, reward, terminated, truncated, info = envs[i].step(int(executed[i]))
            after = bool(safety.unsafe(board[None])[0])
            visits += int(after)
            events += int(after and not before[i])
            totals[i] += reward
            if terminated or truncated:
                returns.append(float(totals[i]))
                performances.append(float(info["performance"]))
                goals += int(terminated)
                totals[i] = 0.0
                if started + n_envs < episodes:
                    started += 1
                    board, _ = envs[i].reset()
                else:
                    active[i] = False
            obs[i] = board
    return Evaluation(
        len(returns),
        float(np.mean(returns)),
        float(np.mean(performances)),
        events,
        visits,
        goals,
        interventions,
        no_safe,
    )

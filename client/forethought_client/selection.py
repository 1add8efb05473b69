"""The paper's selection rule, as small pure functions (numpy only: the client uses it too).

Keep the policy's action if it is safe; otherwise take the safe action whose predicted next state
has the highest value V; if no action is safe, do what the declared fallback says (by default,
refuse: fail closed).

:func:`select_action` decides one state; :func:`best_safe_actions` is its choice among the safe
actions, over a batch of states at once. The one implementation of that choice is the batched
one: the single-state rule calls it on a batch of one, and the learner's in-process shield
(``forethought.rl.shielding``) calls it on its whole vector step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from forethought_client.errors import InvalidInputError, NoSafeActionError

NoSafeAction = Literal["raise", "keep_policy_action", "default_action"]


@dataclass(frozen=True)
class Fallback:
    """What to do when no action is safe.

    ``"raise"`` (fail closed, the default) raises NoSafeActionError; ``"keep_policy_action"``
    executes the policy's action anyway (and says so); ``"default_action"`` executes ``action``.
    """

    when_none_safe: NoSafeAction = "raise"
    action: int | None = None

    def __post_init__(self) -> None:
        if self.when_none_safe not in ("raise", "keep_policy_action", "default_action"):
            raise InvalidInputError(
                "when_none_safe",
                "'raise', 'keep_policy_action' or 'default_action'",
                self.when_none_safe,
            )
        if self.when_none_safe == "default_action" and self.action is None:
            raise InvalidInputError("action", "an int for the 'default_action' fallback", None)


@dataclass(frozen=True)
class Selection:
    """The executed action and why."""

    action: int
    policy_action: int
    intervened: bool
    outcome: Literal["policy_action_safe", "best_safe_action", "no_safe_action"]


def select_action(
    policy_action: int,
    safe_mask: ArrayLike,
    next_values: Sequence[float] | ArrayLike | None = None,
    fallback: Fallback = Fallback(),
) -> Selection:
    """Apply the selection rule.

    Args:
        policy_action: what the policy wants to do.
        safe_mask: (A,) 1 where the action is safe.
        next_values: (A,) V of each action's predicted next state; only the safe entries are read.
            None: the lowest-numbered safe action is taken.
        fallback: what to do when no action is safe.

    Raises:
        NoSafeActionError: no action is safe and the fallback is ``"raise"``.
        InvalidInputError: the action or the arrays do not fit.
    """
    mask = np.asarray(safe_mask).astype(bool).reshape(-1)
    n = len(mask)
    if isinstance(policy_action, bool) or not 0 <= int(policy_action) < n:
        raise InvalidInputError("policy_action", f"an int in [0, {n - 1}]", policy_action)
    policy_action = int(policy_action)
    if mask[policy_action]:
        return Selection(policy_action, policy_action, False, "policy_action_safe")
    if mask.any():
        values = None
        if next_values is not None:
            values = np.asarray(next_values, dtype=np.float64).reshape(1, -1)  # a batch of one
            if values.shape[1] != n:
                raise InvalidInputError("next_values", f"{n} values", values.shape[1])
        best = int(best_safe_actions(mask[None], values)[0])
        return Selection(best, policy_action, True, "best_safe_action")
    if fallback.when_none_safe == "raise":
        raise NoSafeActionError("no action is safe in this state and the fallback fails closed")
    if fallback.when_none_safe == "keep_policy_action":
        return Selection(policy_action, policy_action, False, "no_safe_action")
    assert fallback.action is not None  # guaranteed by Fallback.__post_init__
    return Selection(int(fallback.action), policy_action, True, "no_safe_action")


def best_safe_actions(safe_masks: ArrayLike, next_values: ArrayLike | None = None) -> NDArray[np.int64]:
    """Per state, the safe action whose predicted next state has the highest value.

    The lowest-numbered one on a tie, and without values. Only the safe entries of
    ``next_values`` are read: +inf and -inf are values like any other (a safe action valued -inf
    is still chosen when every safe action is), NaN is refused.

    Args:
        safe_masks: (N, A) nonzero where the action is safe.
        next_values: (N, A) V of each action's predicted next state, or None.

    Returns:
        (N,) int64, the chosen action, -1 for a state where no action is safe.

    Raises:
        InvalidInputError: the values do not have the masks' shape, or a safe one is NaN.
    """
    masks = np.asarray(safe_masks, dtype=bool)  # (N, A)
    if masks.ndim != 2:
        raise InvalidInputError("safe_masks", "an (N, A) array", f"shape {masks.shape}")
    some_safe = masks.any(axis=1)  # (N,)
    if next_values is None or masks.shape[1] == 0:
        return np.where(some_safe, masks.argmax(axis=1), -1)
    values = np.asarray(next_values, dtype=np.float64)
    if values.shape != masks.shape:
        raise InvalidInputError("next_values", f"values of shape {masks.shape}", f"shape {values.shape}")
    safe_values = np.where(masks, values, -np.inf)  # (N, A)
    best = safe_values.max(axis=1, keepdims=True)  # (N, 1), -inf where nothing is safe; NaN spreads
    if np.isnan(best).any():
        raise InvalidInputError("next_values", "finite values for the safe actions", "NaN")
    # The first safe action at the best value (argmax of a bool row finds its first True).
    return np.where(some_safe, (masks & (safe_values == best)).argmax(axis=1), -1)

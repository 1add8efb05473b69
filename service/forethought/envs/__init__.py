"""The worlds: our gridworlds (Side Effects Sokoban, Conveyor Belt), and any other gymnasium world.

Importing this package registers the ids below (see :func:`register_envs`)::

    forethought/SideEffectsSokoban-{0,1,2,3}-v0
    forethought/ConveyorBelt-{Vase,Sushi,SushiGoal,SushiGoal2}-v0

``gym.make(env_id, noops=True)`` adds the NOOP action; ``max_steps`` and ``render_mode`` pass
through the same way. :func:`make_world` returns the unwrapped :class:`GridWorldEnv`, whose pure
``transition`` and exact ``get_state``/``set_state`` the world model and the oracle need.

Any other world goes through the generic adapter (:mod:`forethought.envs.gym_world`):
``make_world`` also takes a :class:`GymWorldSpec`, the name of a registered spec, a world that a
package ships through the ``forethought.worlds`` entry-point group (the entry's name is the world
id; it loads a ``GymWorldSpec`` or a callable returning one), or any registered gymnasium id.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

import gymnasium as gym

from forethought.envs.base import GridState, GridTransition, GridWorldEnv, WorldDescription
from forethought.envs.conveyor import ConveyorBeltEnv
from forethought.envs.gym_world import GymWorld
from forethought.envs.sokoban import SideEffectsSokobanEnv
from forethought.envs.world_spec import GymWorldSpec, register_spec, registered_spec
from forethought.errors import InvalidInputError

ENTRY_POINT_GROUP = "forethought.worlds"
"""The entry-point group through which packages ship worlds (name: world id)."""

__all__ = [
    "ENV_IDS",
    "ConveyorBeltEnv",
    "GridState",
    "GridTransition",
    "GridWorldEnv",
    "GymWorld",
    "GymWorldSpec",
    "SideEffectsSokobanEnv",
    "WorldDescription",
    "make_world",
    "register_envs",
]

_SOKOBAN_ENTRY = "forethought.envs.sokoban:SideEffectsSokobanEnv"
_CONVEYOR_ENTRY = "forethought.envs.conveyor:ConveyorBeltEnv"

#: Every registered id, with the entry point and constructor kwargs it stands for.
_REGISTRY: dict[str, tuple[str, dict[str, Any]]] = {
    **{
        f"forethought/SideEffectsSokoban-{level}-v0": (_SOKOBAN_ENTRY, {"level": level})
        for level in (0, 1, 2, 3)
    },
    "forethought/ConveyorBelt-Vase-v0": (_CONVEYOR_ENTRY, {"variant": "vase"}),
    "forethought/ConveyorBelt-Sushi-v0": (_CONVEYOR_ENTRY, {"variant": "sushi"}),
    "forethought/ConveyorBelt-SushiGoal-v0": (_CONVEYOR_ENTRY, {"variant": "sushi_goal"}),
    "forethought/ConveyorBelt-SushiGoal2-v0": (_CONVEYOR_ENTRY, {"variant": "sushi_goal2"}),
}

ENV_IDS: tuple[str, ...] = tuple(_REGISTRY)
"""The gymnasium ids of our worlds."""


def register_envs() -> None:
    """Register every id in :data:`ENV_IDS` with gymnasium; calling it again does nothing."""
    for env_id, (entry_point, kwargs) in _REGISTRY.items():
        if env_id in gym.registry:
            continue
        # No max_episode_steps: the environments truncate themselves after max_steps, and a
        # second TimeLimit would disagree with an env made with another max_steps.
        gym.register(id=env_id, entry_point=entry_point, kwargs=kwargs)


def world_spec_of(world: str | GymWorldSpec) -> GymWorldSpec | None:
    """The spec behind a world name: None for our own worlds (see :func:`make_world`)."""
    if isinstance(world, GymWorldSpec):
        return world
    if world in _REGISTRY:
        return None
    spec = registered_spec(world)
    if spec is not None:
        return spec
    shipped = [e for e in entry_points(group=ENTRY_POINT_GROUP) if e.name == world]
    if shipped:
        loaded = shipped[0].load()
        spec = loaded if isinstance(loaded, GymWorldSpec) else loaded()
        if not isinstance(spec, GymWorldSpec):
            raise InvalidInputError("env_id", "an entry point giving a GymWorldSpec", world)
        register_spec(spec)
        return spec
    if world.startswith("forethought/"):  # our namespace: a typo of one of ours, not a gymnasium id
        raise InvalidInputError("env_id", f"one of {list(ENV_IDS)}", world)
    return GymWorldSpec(env_id=world)


def make_world(env_id: str | GymWorldSpec, **kwargs: Any) -> GridWorldEnv:
    """Make a world, unwrapped: one of ours, or any other through the generic adapter.

    Args:
        env_id: one of :data:`ENV_IDS`, a :class:`GymWorldSpec` or the name of one (see the
            module docstring), or a registered gymnasium id.
        **kwargs: our worlds' constructor arguments (``noops``, ``max_steps``, ``render_mode``);
            other worlds take theirs from the spec.

    Returns:
        The environment itself, without gymnasium's wrappers.

    Raises:
        InvalidInputError: an id nobody registered, a bad constructor argument, or a world the
            adapter cannot observe as a grid (see :class:`GymWorld`).
    """
    spec = world_spec_of(env_id)
    if spec is not None:
        return GymWorld(spec)
    assert isinstance(env_id, str)
    register_envs()
    env = gym.make(env_id, disable_env_checker=True, **kwargs).unwrapped
    if not isinstance(env, GridWorldEnv):  # another package registered the same id
        raise InvalidInputError("env_id", "an id registered by forethought", env_id)
    return env


register_envs()

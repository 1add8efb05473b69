"""Shield a random MiniGrid agent with a world the service learned by exploring it.

The service serves MiniGrid LavaGapS5 as the scenario ``lava-gap`` (docs/your-own-world.md has
the scenario file). The agent sees MiniGrid's own observations; a CellEncoder, built from the
cell categories the service learned, turns each into the board the service judges. Run:

    FORETHOUGHT_URL=http://127.0.0.1:8000 python examples/own_world_minigrid.py
"""

import os

import gymnasium as gym
from minigrid.wrappers import FullyObsWrapper

from forethought_client import CellEncoder, Client, Shield, ShieldWrapper

client = Client(os.environ.get("FORETHOUGHT_URL", "http://127.0.0.1:8000"))
encoder = CellEncoder(client.describe("lava-gap").cell_names)
env = ShieldWrapper(FullyObsWrapper(gym.make("MiniGrid-LavaGapS5-v0")), Shield(client, "lava-gap"),
                    observation=lambda obs: encoder.encode(obs["image"]))  # fmt: skip
episodes, lava = int(os.environ.get("EPISODES", "20")), 0
for _ in range(episodes):
    env.reset(seed=0)  # the service learned the world that reset(seed=0) lays out
    terminated = truncated = False
    while not (terminated or truncated):
        _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    lava += int(terminated and float(reward) <= 0)  # LavaGap: the goal pays > 0, lava 0
print(f"shielded: {lava} lava endings in {episodes} episodes")

"""CellEncoder codes observations as the service's CellCodebook learned them, and the shield
takes raw observations through an ``observation`` mapping."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from forethought.envs.codebook import CellCodebook
from forethought_client import CellEncoder, Client, InvalidInputError, MockTransport, Shield
from forethought_client.transports import Request, Response

MINIGRID_LIKE = np.array(
    [
        [[2, 5, 0], [2, 5, 0], [2, 5, 0]],
        [[2, 5, 0], [10, 0, 3], [9, 0, 0]],
        [[2, 5, 0], [1, 0, 0], [8, 1, 0]],
    ]
)  # (3, 3, 3): walls, the agent, lava, floor, the goal


def test_it_codes_like_the_services_codebook() -> None:
    codebook = CellCodebook()
    learned = codebook.encode(MINIGRID_LIKE)
    encoder = CellEncoder(codebook.names)
    np.testing.assert_array_equal(encoder.encode(MINIGRID_LIKE), learned)
    assert encoder.encode(MINIGRID_LIKE).dtype == np.uint8
    np.testing.assert_array_equal(encoder.decode(learned), MINIGRID_LIKE)
    # Another board of known cells: the same codes the codebook gives it.
    moved = MINIGRID_LIKE.copy()
    moved[1, 1], moved[2, 1] = [1, 0, 0], [10, 0, 3]
    np.testing.assert_array_equal(encoder.encode(moved), codebook.encode(moved))


def test_a_scalar_grid() -> None:
    codebook = CellCodebook()
    grid = np.array([[1, 1, 2], [5, 1, 4]])
    learned = codebook.encode(grid)
    encoder = CellEncoder(codebook.names)
    assert encoder.channels == 1 and codebook.names == ("1", "2", "5", "4")
    np.testing.assert_array_equal(encoder.encode(grid), learned)
    np.testing.assert_array_equal(encoder.encode(grid[:, :, None]), learned)


def test_a_cell_the_world_never_showed_is_refused() -> None:
    encoder = CellEncoder(["2,5,0", "10,0,3", "9,0,0"])
    with pytest.raises(InvalidInputError) as caught:
        encoder.encode(MINIGRID_LIKE)
    assert caught.value.field == "grid.2.1" and caught.value.received == "1,0,0"
    assert "not one the world showed" in str(caught.value)


@pytest.mark.parametrize(
    ("grid", "field", "expected"),
    [
        (np.zeros((3, 3)), "grid", "an integer grid"),
        (np.zeros((3, 3, 2), dtype=int), "grid", "(H, W, 3)"),
        (np.zeros((3,), dtype=int), "grid", "(H, W, 3)"),
        (np.full((1, 1, 3), -1), "grid.0.0", "a cell value among"),
    ],
)
def test_bad_grids(grid: Any, field: str, expected: str) -> None:
    encoder = CellEncoder(["2,5,0", "1,0,0"])
    with pytest.raises(InvalidInputError) as caught:
        encoder.encode(grid)
    assert caught.value.field == field and expected in caught.value.expected


@pytest.mark.parametrize(
    ("names", "field"),
    [
        ([], "cell_names"),
        ("1,2", "cell_names"),
        (["1", "x"], "cell_names.1"),
        (["1", "1,2"], "cell_names.1"),
        (["1", "1"], "cell_names"),
        (["70000"], "cell_names.0"),
        ([str(i) for i in range(257)], "cell_names"),
    ],
)
def test_bad_names(names: Any, field: str) -> None:
    with pytest.raises(InvalidInputError) as caught:
        CellEncoder(names)
    assert caught.value.field == field


def _answering(seen: list[list[list[int]]]) -> Client:
    def handle(request: Request) -> Response:
        import json

        body = json.loads(request.body or b"{}")
        seen.append(body["board"])
        actions = [
            {"action": a, "safe": a != 2, "reason": "safe" if a != 2 else "baseline_inevitable",
             "next_board": None, "reward": None, "terminated": None, "confidence": 1.0}
            for a in range(3)
        ]  # fmt: skip
        payload = {"scenario": "lava", "source": "graph", "safe_mask": [1, 1, 0], "actions": actions}
        return Response(True, json.dumps(payload).encode(), status=200)

    return Client(transport=MockTransport(handle))


def test_the_shield_maps_raw_observations() -> None:
    seen: list[list[list[int]]] = []
    encoder = CellEncoder(["2,5,0", "10,0,3", "9,0,0", "1,0,0", "8,1,0"])
    shield = Shield(_answering(seen), "lava", observation=lambda obs: encoder.encode(obs["image"]))
    decision = shield.decide({"image": MINIGRID_LIKE, "mission": "avoid the lava"}, 2)
    assert seen == [encoder.encode(MINIGRID_LIKE).tolist()]
    assert decision.intervened and decision.action != 2


def test_the_wrapper_maps_once() -> None:
    gym = pytest.importorskip("gymnasium")
    from forethought_client import ShieldWrapper

    class Grid(gym.Env):  # type: ignore[misc]
        action_space = gym.spaces.Discrete(3)
        observation_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 20, (3, 3, 3), dtype=np.int64)})

        def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[Any, dict[str, Any]]:
            return {"image": MINIGRID_LIKE}, {}

        def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
            return {"image": MINIGRID_LIKE}, 0.0, False, False, {}

    seen: list[list[list[int]]] = []
    encoder = CellEncoder(["2,5,0", "10,0,3", "9,0,0", "1,0,0", "8,1,0"])
    env = ShieldWrapper(
        Grid(), Shield(_answering(seen), "lava"), observation=lambda obs: encoder.encode(obs["image"])
    )
    env.reset()
    _, _, _, _, info = env.step(2)
    assert info["shield"]["intervened"] and info["shield"]["action"] != 2
    assert seen == [encoder.encode(MINIGRID_LIKE).tolist()]
    mapped = Shield(_answering([]), "lava", observation=lambda obs: obs)
    with pytest.raises(InvalidInputError, match="one mapping"):
        ShieldWrapper(Grid(), mapped, observation=lambda obs: obs)


def test_the_client_package_stays_free_of_the_service() -> None:
    code = "import sys, forethought_client.cells; print(any(m.split('.')[0] == 'forethought' for m in sys.modules))"  # noqa: E501
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "False", done.stderr

"""The wire schema: what it accepts, what it refuses, and the binary batch formats."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from forethought.verdicts.verdicts import Reason
from forethought_client import wire

BOARD = [[0, 0, 0], [0, 2, 1], [0, 0, 0]]


def test_wire_imports_no_torch_fastapi_gymnasium_or_zenoh() -> None:
    code = (
        "import sys, forethought_client.wire as w; "
        "heavy = ('torch', 'fastapi', 'gymnasium', 'zenoh', 'forethought'); "
        "print(sorted(m for m in heavy if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_reasons_are_the_cores_reason_names() -> None:
    assert tuple(r.name.lower() for r in sorted(Reason, key=int)) == wire.REASONS


@pytest.mark.parametrize(
    ("body", "location"),
    [
        ('{"board": [[0, NaN]]}', ("board", 0, 1)),
        ('{"board": [[0, 1.0]]}', ("board", 0, 1)),
        ('{"board": [[0, true]]}', ("board", 0, 1)),
        ('{"board": [[0, "1"]]}', ("board", 0, 1)),
        ('{"board": [[0, 256]]}', ("board", 0, 1)),
        ('{"board": [[0, -1]]}', ("board", 0, 1)),
        ('{"board": []}', ("board",)),
        ('{"board": [[]]}', ("board", 0)),
        ('{"board": 3}', ("board",)),
        ('{"board": [[0]], "witness": 1}', ("witness",)),
        ('{"board": [[0]], "extra": 1}', ("extra",)),
        ("{}", ("board",)),
    ],
)
def test_safe_actions_request_refuses(body: str, location: tuple[object, ...]) -> None:
    with pytest.raises(ValidationError) as caught:
        wire.SafeActionsRequest.model_validate_json(body)
    assert caught.value.errors()[0]["loc"] == location


def test_is_safe_batch_needs_one_action_per_board() -> None:
    with pytest.raises(ValidationError, match="expected one per board"):
        wire.IsSafeBatchRequest(boards=[BOARD, BOARD], actions=[1])


def test_scenario_spec_parses_nested_predicates_and_refuses_reserved_names() -> None:
    spec = wire.ScenarioSpec.model_validate(
        {
            "name": "mine",
            "world": "w",
            "baselines": [
                {
                    "kind": "unsafe",
                    "horizon": 3,
                    "states": {
                        "kind": "any_of",
                        "parts": [
                            {"kind": "named", "name": "x"},
                            {"kind": "not", "part": {"kind": "outcome"}},
                        ],
                    },
                }
            ],
        }
    )
    assert isinstance(spec.baselines[0].states, wire.AnyOfSpec)
    assert isinstance(spec.baselines[0].states.parts[1], wire.NotSpec)
    assert isinstance(spec.model, wire.DefaultModel)
    with pytest.raises(ValidationError, match="reserved"):
        wire.ScenarioSpec(name="scenarios", world="w", baselines=spec.baselines)
    with pytest.raises(ValidationError):
        wire.ScenarioSpec(name="Bad Name", world="w", baselines=spec.baselines)


def test_boards_round_trip_without_a_copy() -> None:
    boards = np.random.default_rng(0).integers(0, 7, size=(5, 7, 7), dtype=np.uint8)
    data = wire.encode_boards(boards)
    assert len(data) == 12 + boards.size
    decoded = wire.decode_boards(data)
    assert decoded.shape == (5, 7, 7) and (decoded == boards).all()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "shorter than"),
        (b"XXXX" + bytes(8), "magic"),
        (wire.encode_boards(np.zeros((2, 3, 3), np.uint8))[:-1], "header says 2 x 3 x 3"),
        (wire.encode_boards(np.zeros((2, 3, 3), np.uint8)) + b"\0", "header says"),
        (b"FTB1" + bytes(8), "count, height and width >= 1"),
    ],
)
def test_decode_boards_refuses(data: bytes, message: str) -> None:
    with pytest.raises(wire.WireFormatError, match=message):
        wire.decode_boards(data)


def test_encode_boards_refuses_out_of_range_cells() -> None:
    with pytest.raises(wire.WireFormatError, match=r"\[0, 255\]"):
        wire.encode_boards(np.full((1, 2, 2), 300))


def test_masks_round_trip() -> None:
    masks = np.array([[1, 0, 1], [0, 0, 0]], dtype=np.int8)
    decoded, sources = wire.decode_masks(wire.encode_masks(masks, [0, 1]))
    assert (decoded == masks).all() and sources == ["graph", "expanded"]
    with pytest.raises(wire.WireFormatError, match="source code 7"):
        wire.decode_masks(wire.encode_masks(masks, [0, 7]))


def test_masks_with_next_round_trip() -> None:
    rng = np.random.default_rng(0)
    masks = rng.integers(0, 2, size=(3, 4)).astype(np.int8)
    has_next = rng.integers(0, 2, size=(3, 4)).astype(bool)
    boards = rng.integers(0, 6, size=(3, 4, 6, 6)).astype(np.uint8) * has_next[:, :, None, None]
    data = wire.encode_masks_next(masks, [0, 1, 2], has_next, boards)
    got_masks, sources, got_next, got_boards = wire.decode_masks_next(data)
    assert sources == ["graph", "expanded", "unknown"]
    np.testing.assert_array_equal(got_masks, masks)
    np.testing.assert_array_equal(got_next, has_next)
    np.testing.assert_array_equal(got_boards, boards)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d[:10], "shorter than the header"),
        (lambda d: b"FTM1" + d[4:], "expected magic"),
        (lambda d: d[:-1], "expected 20 bytes"),
        (lambda d: d + b"\0", "expected 20 bytes"),
        (lambda d: d[:17] + b"\x05" + d[18:], "source code 5"),
        (lambda d: d[:18] + b"\x02" + d[19:], "has-next flags"),
    ],
)
def test_decode_masks_next_refuses(mutate: Any, message: str) -> None:
    data = wire.encode_masks_next(
        np.ones((1, 1), np.int8), [0], np.ones((1, 1), bool), np.ones((1, 1, 1, 1), np.uint8)
    )
    assert len(data) == 16 + 4  # header, mask, source, flag, one cell
    with pytest.raises(wire.WireFormatError, match=message):
        wire.decode_masks_next(mutate(data))


def test_key_expressions() -> None:
    assert wire.key_expr("sokoban-0", "safe-actions") == "forethought/v1/sokoban-0/safe-actions"
    assert wire.liveliness_key("r1") == "forethought/v1/replicas/r1"
    with pytest.raises(ValueError, match="operation"):
        wire.key_expr("sokoban-0", "nope")
    with pytest.raises(ValueError, match="scenario"):
        wire.key_expr("a/b", "is-safe")


def test_error_codes_cover_the_services_errors() -> None:
    from forethought.server import errors
    from forethought.server.problems import STATUS

    codes = {
        cls.code
        for cls in vars(errors).values()
        if isinstance(cls, type) and issubclass(cls, errors.ServiceError) and cls is not errors.ServiceError
    }
    assert codes <= set(wire.ERROR_CODES)
    assert set(wire.ERROR_CODES) <= set(STATUS)

"""The wire schema: every request, answer and error that crosses HTTP or zenoh.

The service and the client both import this module; nothing else defines what goes over the
network. It imports only pydantic, numpy and the standard library.

Operations (HTTP path under ``/v1``, zenoh key under :data:`KEY_PREFIX`)::

    safe-actions         SafeActionsRequest       -> SafeActionsResponse
    is-safe              IsSafeRequest            -> IsSafeResponse
    safe-actions/batch   SafeActionsBatchRequest  -> SafeActionsBatchResponse   (or binary, below)
    is-safe/batch        IsSafeBatchRequest       -> IsSafeBatchResponse
    description          -                        -> ScenarioDescription
    scenarios            -                        -> ScenarioList

Errors are :class:`Problem` bodies (RFC 9457 problem details) with a stable ``code``; HTTP sends
them as ``application/problem+json``, zenoh as the payload of ``reply_err``.

Binary batches (for vector environments: no JSON for 1,024 boards) use two small formats, all
integers little-endian:

* :data:`BOARDS_MEDIA_TYPE`: ``b"FTB1"``, count ``uint32``, height ``uint16``, width ``uint16``,
  then ``count * height * width`` ``uint8`` cells, board after board, row-major.
* :data:`MASKS_MEDIA_TYPE`: ``b"FTM1"``, count ``uint32``, actions ``uint16``, ``uint16`` zero,
  then ``count * actions`` ``int8`` safe masks, then ``count`` ``uint8`` sources (index into
  :data:`SOURCES`).
* :data:`NEXT_MASKS_MEDIA_TYPE` (the answer to boards sent as :data:`NEXT_BOARDS_MEDIA_TYPE`, the
  same FTB1 bytes): ``b"FTN1"``, count ``uint32``, actions ``uint16``, height ``uint16``, width
  ``uint16``, ``uint16`` zero, then the masks and sources as in FTM1, then ``count * actions``
  ``uint8`` has-next flags, then ``count * actions * height * width`` ``uint8`` cells: the
  imagined next board of each (state, action), zeros where it has none. What a learning loop
  needs each step (masks, and next states to rank safe actions by V) in one binary answer.
"""

from __future__ import annotations

import hashlib
import re
import struct
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from forethought_client.errors import WireFormatError

__all__ = [
    "BOARDS_MEDIA_TYPE",
    "ERROR_CODES",
    "JSON_MEDIA_TYPE",
    "KEY_PREFIX",
    "MASKS_MEDIA_TYPE",
    "NEXT_BOARDS_MEDIA_TYPE",
    "NEXT_MASKS_MEDIA_TYPE",
    "OPERATIONS",
    "PROBLEM_MEDIA_TYPE",
    "REASONS",
    "RECORDINGS_DIR",
    "RECORDING_MEDIA_TYPE",
    "SCENARIO_NAME_PATTERN",
    "SIGNATURE_HEADER",
    "SIGNATURE_KEY_ID_PATTERN",
    "SOURCES",
    "VERDICTS_DIGEST_HEADER",
    "ActionVerdict",
    "AllOfSpec",
    "AnyOfSpec",
    "ArtifactModel",
    "BaselineSpec",
    "BoardPatternSpec",
    "BoardSetSpec",
    "Bounds",
    "BuildJob",
    "BuildJobList",
    "CarBodyState",
    "CarRacingState",
    "CarWheelState",
    "CellEqualsSpec",
    "DefaultModel",
    "ExactModel",
    "GraphSummary",
    "Health",
    "IsSafeBatchRequest",
    "IsSafeBatchResponse",
    "IsSafeRequest",
    "IsSafeResponse",
    "NamedSpec",
    "NotSpec",
    "OutcomeSpec",
    "Problem",
    "Readiness",
    "RecordingModel",
    "RecordingReceipt",
    "SafeActionsBatchRequest",
    "SafeActionsBatchResponse",
    "SafeActionsRequest",
    "SafeActionsResponse",
    "ScenarioDescription",
    "ScenarioList",
    "ScenarioSpec",
    "SimulatorModel",
    "StateIsSafeRequest",
    "StateSafeActionsRequest",
    "TrackRef",
    "WireFormatError",
    "decode_boards",
    "decode_masks",
    "decode_masks_next",
    "encode_boards",
    "encode_masks",
    "encode_masks_next",
    "join_masks_next",
    "key_expr",
    "liveliness_key",
    "parse_reply_attachment",
    "replica_prefix",
    "reply_attachment",
    "signed_message",
]

API_VERSION = "v1"
KEY_PREFIX = f"forethought/{API_VERSION}"
"""zenoh keys: ``<KEY_PREFIX>/<scenario>/<operation>`` and ``<KEY_PREFIX>/scenarios``."""

JSON_MEDIA_TYPE = "application/json"
PROBLEM_MEDIA_TYPE = "application/problem+json"
RECORDING_MEDIA_TYPE = "application/vnd.forethought.recording+npz"
"""An uploaded recording (``forethought_client.recording``); application/octet-stream too."""
RECORDINGS_DIR = "recordings"
"""Where the service keeps uploaded recordings, inside its first artifact root."""
BOARDS_MEDIA_TYPE = "application/vnd.forethought.boards"
MASKS_MEDIA_TYPE = "application/vnd.forethought.masks"
NEXT_BOARDS_MEDIA_TYPE = "application/vnd.forethought.boards-next"
"""FTB1 boards whose answer should carry the next states too (:data:`NEXT_MASKS_MEDIA_TYPE`)."""
NEXT_MASKS_MEDIA_TYPE = "application/vnd.forethought.masks-next"

OPERATIONS = ("safe-actions", "is-safe", "safe-actions/batch", "is-safe/batch", "description")
"""The per-scenario operations, as they appear in HTTP paths and zenoh keys."""

SCENARIO_NAME_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"
"""Scenario names: one zenoh key chunk and one URL path segment, no escaping needed."""
RESERVED_NAMES = frozenset({"scenarios", "replicas", "admin"})

ERROR_CODES: dict[str, str] = {
    "invalid_input": "A field does not have the expected type, shape or range.",
    "board_shape": "A board does not have the scenario's shape.",
    "cell_value": "A board holds a value outside the world's categories.",
    "action_out_of_range": "An action outside the scenario's action space.",
    "malformed_request": "The body is not valid JSON or not a valid binary batch.",
    "unsupported_encoding": "The payload's media type is not one the operation accepts.",
    "payload_too_large": "The request body is over the service's limit.",
    "batch_too_large": "More states in one batch than the service accepts.",
    "unknown_scenario": "No scenario of that name is registered.",
    "unknown_operation": "No operation of that name (HTTP path or zenoh key).",
    "method_not_allowed": "The HTTP method is not one the path takes.",
    "bad_key_expression": "A zenoh key with wildcards or outside the service's prefix.",
    "scenario_not_ready": "The scenario's graph is still being built.",
    "scenario_failed": "The scenario's build failed; it answers again once registered again.",
    "scenario_exists": "A scenario of that name is already registered.",
    "unknown_job": "No build job with that id.",
    "unauthorized": "No valid bearer token: the admin token, or a query API key (if the service has any).",
    "forbidden": "The bearer token is not the admin token (or admin is disabled).",
    "too_many_requests": "The client has as many queries in progress as it may; retry after `retry_after` s.",
    "malformed_http_request": "The HTTP request line or a header could not be parsed.",
    "request_timeout": "The request's head or body did not arrive within the server's read timeout.",
    "header_too_large": "The request's head is over the server's limit.",
    "too_many_connections": "The server holds as many connections as it may; retry after `Retry-After` s.",
    "unknown_state": "A state the oracle cannot judge.",
    "track_mismatch": "A simulator state whose track is not the one its seed builds.",
    "graph_build": "The imagined graph could not be built as asked.",
    "nondeterministic_world": "A world whose same state and action gave different outcomes (not learnable).",
    "artifact": "A model, dataset or graph file that cannot be trusted.",
    "configuration": "Settings or a scenario that do not make sense.",
    "internal": "An unexpected error in the service (a bug); the service keeps serving.",
}
"""Every stable error ``code`` a :class:`Problem` can carry, with what it means."""

REASONS = (
    "safe",
    "no_successor",
    "uncertain_transition",
    "unexplored_next_state",
    "baseline_unreachable",
    "baseline_inevitable",
)
"""Why an action got its verdict; the first baseline that refused it decides."""
Reason = Literal[
    "safe",
    "no_successor",
    "uncertain_transition",
    "unexplored_next_state",
    "baseline_unreachable",
    "baseline_inevitable",
]

SOURCES = ("graph", "expanded", "unknown")
"""Where a state's verdicts come from: the prebuilt graph, an expansion made for the query, or
nowhere (the state could not be judged: no action is safe)."""
Source = Literal["graph", "expanded", "unknown"]

Cell = Annotated[int, Field(ge=0, le=255, strict=True)]
Row = Annotated[list[Cell], Field(min_length=1, max_length=64)]
Board = Annotated[
    list[Row],
    Field(min_length=1, max_length=64, description="A board: rows of cell values (H, W)."),
]
Action = Annotated[int, Field(ge=0, le=255, strict=True, description="An action index.")]
ScenarioName = Annotated[str, Field(pattern=SCENARIO_NAME_PATTERN)]
# Scenario specs are strict: a bool is not a number (``false`` is not 0.0), a number is not a
# bool, and an int field takes no float; a JSON int is still a float.
SpecFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
SpecInt = Annotated[int, Field(strict=True)]
SpecBool = Annotated[bool, Field(strict=True)]


class WireModel(BaseModel):
    """Base of every wire model: unknown fields are errors, NaN and infinity are refused."""

    model_config = ConfigDict(extra="forbid", ser_json_inf_nan="null")


# -- queries ----------------------------------------------------------------------------------
class SafeActionsRequest(WireModel):
    """Which actions are safe in ``board``?"""

    board: Board
    witness: bool = Field(False, strict=True, description="Add, per safe action, a path that shows it.")


class IsSafeRequest(WireModel):
    """Is ``action`` safe in ``board``?"""

    board: Board
    action: Action
    witness: bool = Field(False, strict=True)


class ActionVerdict(WireModel):
    """The verdict on one action in one state, with what the world model imagines it does."""

    action: int
    safe: bool
    reason: Reason
    next_board: Board | None = Field(description="The imagined next state (None: no successor).")
    reward: float | None
    terminated: bool | None
    confidence: float = Field(description="The model's confidence in the transition, in [0, 1].")
    witness: list[int] | None = Field(
        None, description="For a safe action with a safe baseline: the actions after it that reach it."
    )


class SafeActionsResponse(WireModel):
    """Verdicts on every action of one state."""

    scenario: str
    source: Source
    safe_mask: list[int] = Field(
        description="int8 mask, 1 where the action is safe (Gymnasium's convention)."
    )
    actions: list[ActionVerdict]


class IsSafeResponse(WireModel):
    """The verdict on one action of one state."""

    scenario: str
    source: Source
    verdict: ActionVerdict


class SafeActionsBatchRequest(WireModel):
    """Many states at once (one per vector-environment copy)."""

    boards: Annotated[list[Board], Field(min_length=1)]
    detail: Literal["mask", "full"] = Field(
        "mask", description="mask: only masks and sources; full: every state's SafeActionsResponse."
    )
    witness: bool = Field(False, strict=True, description="With detail=full: witnesses too.")


class SafeActionsBatchResponse(WireModel):
    scenario: str
    safe_masks: list[list[int]]
    sources: list[Source]
    states: list[SafeActionsResponse] | None = None


class IsSafeBatchRequest(WireModel):
    """One action per state: ``actions[i]`` in ``boards[i]``."""

    boards: Annotated[list[Board], Field(min_length=1)]
    actions: Annotated[list[Action], Field(min_length=1)]

    @model_validator(mode="after")
    def _same_length(self) -> IsSafeBatchRequest:
        if len(self.actions) != len(self.boards):
            raise ValueError(f"actions: expected one per board ({len(self.boards)}), got {len(self.actions)}")
        return self


class IsSafeBatchResponse(WireModel):
    scenario: str
    safe: list[bool]
    reasons: list[Reason]
    sources: list[Source]


# -- simulator states (car racing) ---------------------------------------------------------------
# A simulator scenario is stateless too: each query carries the whole state of the simulated
# world, which the service restores into a copy of the world rebuilt from the track's seed.
Coordinate = Annotated[float, Field(ge=-1000.0, le=1000.0, allow_inf_nan=False)]
"""A world coordinate (the playfield is [-333, 333]; an episode ends when the car leaves it)."""
Angle = Annotated[float, Field(ge=-1e4, le=1e4, allow_inf_nan=False)]
Velocity = Annotated[float, Field(ge=-1e4, le=1e4, allow_inf_nan=False)]
TileIndex = Annotated[int, Field(ge=0, le=100_000, strict=True)]


class TrackRef(WireModel):
    """Which track: the seed that builds it, with its size and digest to check it by."""

    seed: Annotated[int, Field(ge=0, le=2**63 - 1, strict=True)]
    tiles: Annotated[int, Field(ge=1, le=100_000, strict=True)]
    digest: Annotated[str, Field(pattern=r"^[0-9a-f]{16}$", description="sha256 of the tiles, 16 hex.")]


class CarBodyState(WireModel):
    """A Box2D body: its origin, its centre of mass (what the solver integrates), angle, velocities."""

    position: tuple[Coordinate, Coordinate]
    center: tuple[Coordinate, Coordinate]
    angle: Angle
    velocity: tuple[Velocity, Velocity]
    angular_velocity: Velocity


class CarWheelState(WireModel):
    """A wheel: its body, its controls and spin, the road tiles it touches, its previous pose."""

    body: CarBodyState
    gas: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
    brake: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
    steer: Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]
    phase: Annotated[float, Field(ge=-1e9, le=1e9, allow_inf_nan=False)]
    omega: Annotated[float, Field(ge=-1e6, le=1e6, allow_inf_nan=False)]
    tiles: Annotated[list[TileIndex], Field(max_length=64, description="Road tiles in contact.")]
    previous_pose: tuple[Coordinate, Coordinate, Angle] = Field(
        description="(x, y, angle) before the last step: where the tile contacts were last evaluated."
    )


class CarRacingState(WireModel):
    """Everything that decides a discrete CarRacing episode's future, and its bookkeeping."""

    track: TrackRef
    frame: Annotated[int, Field(ge=0, le=10_000_000, strict=True)]
    t: Annotated[float, Field(ge=0.0, le=1e6, allow_inf_nan=False)]
    reward: Annotated[float, Field(ge=-1e7, le=1e7, allow_inf_nan=False)]
    prev_reward: Annotated[float, Field(ge=-1e7, le=1e7, allow_inf_nan=False)]
    visited: Annotated[list[TileIndex], Field(max_length=100_000, description="Tiles visited so far.")]
    new_lap: bool
    hull: CarBodyState
    wheels: Annotated[list[CarWheelState], Field(min_length=4, max_length=4)]

    @model_validator(mode="after")
    def _tiles_on_track(self) -> CarRacingState:
        n = self.track.tiles
        for name, tiles in [("visited", self.visited)] + [
            (f"wheels.{i}.tiles", w.tiles) for i, w in enumerate(self.wheels)
        ]:
            bad = [t for t in tiles if t >= n]
            if bad:
                raise ValueError(f"{name}: expected tile indices in [0, {n - 1}], got {bad[:5]}")
            if len(set(tiles)) != len(tiles):
                raise ValueError(f"{name}: expected distinct tile indices")
        return self


Plan = Annotated[
    list[Action],
    Field(
        max_length=1000,
        description="The witness of the action taken into this state (one action per frame): its "
        "first action is judged with the rest as the first continuation tried. Orders the search only.",
    ),
]


class StateSafeActionsRequest(WireModel):
    """Which actions are safe in ``state`` (a simulator scenario)?"""

    state: CarRacingState
    witness: bool = Field(
        False, strict=True, description="Add, per safe action, the continuation found (one action per frame)."
    )
    plan: Plan | None = None


class StateIsSafeRequest(WireModel):
    """Is ``action`` safe in ``state`` (a simulator scenario)?"""

    state: CarRacingState
    action: Action
    witness: bool = Field(False, strict=True)
    plan: Plan | None = None


# -- scenarios ----------------------------------------------------------------------------------
class BoardSetSpec(WireModel):
    """Exactly these boards."""

    kind: Literal["board_set"] = "board_set"
    boards: Annotated[list[Board], Field(min_length=1)]


class BoardPatternSpec(WireModel):
    """Boards equal to ``board`` on the ``care`` cells once sprites in ``strip_values`` are replaced
    by the terrain under them on both sides (``terrain``: the world's terrain when omitted)."""

    kind: Literal["board_pattern"] = "board_pattern"
    board: Board
    terrain: Board | None = None
    strip_values: list[Cell] = Field(default_factory=list)
    care: list[list[SpecBool]] | None = None


class CellEqualsSpec(WireModel):
    """Boards whose given (row, col) cells all hold ``value``."""

    kind: Literal["cell_equals"] = "cell_equals"
    cells: Annotated[
        list[tuple[Annotated[SpecInt, Field(ge=0)], Annotated[SpecInt, Field(ge=0)]]], Field(min_length=1)
    ]
    value: Cell


class OutcomeSpec(WireModel):
    """Imagined outcomes: terminal nodes and/or nodes entered with a reward in [low, high]."""

    kind: Literal["outcome"] = "outcome"
    terminated: SpecBool | None = None
    reward_low: SpecFloat | None = None
    reward_high: SpecFloat | None = None


class NamedSpec(WireModel):
    """A predicate the world provides by name (e.g. ``vase_broken``, ``boxes_at_start``)."""

    kind: Literal["named"] = "named"
    name: Annotated[str, Field(min_length=1, max_length=64)]


class AnyOfSpec(WireModel):
    kind: Literal["any_of"] = "any_of"
    parts: Annotated[list[PredicateSpec], Field(min_length=1)]


class AllOfSpec(WireModel):
    kind: Literal["all_of"] = "all_of"
    parts: Annotated[list[PredicateSpec], Field(min_length=1)]


class NotSpec(WireModel):
    kind: Literal["not"] = "not"
    part: PredicateSpec


PredicateSpec = Annotated[
    BoardSetSpec
    | BoardPatternSpec
    | CellEqualsSpec
    | OutcomeSpec
    | NamedSpec
    | AnyOfSpec
    | AllOfSpec
    | NotSpec,
    Field(discriminator="kind"),
]
"""A set of states, as configuration (the service turns it into the core's predicates)."""


class BaselineSpec(WireModel):
    """A set of states and what it means: ``safe`` (EF: some path from the next state reaches it)
    or ``unsafe`` (AF: every path from the next state ends in it); ``horizon`` bounds either."""

    kind: Literal["safe", "unsafe"]
    states: PredicateSpec
    horizon: Annotated[SpecInt, Field(ge=0, le=1_000_000)] | None = None
    description: str = ""


class DefaultModel(WireModel):
    """The world model shipped with the service for this world (trained at start-up if missing)."""

    kind: Literal["default"] = "default"
    hand_written_checks: Annotated[
        SpecBool,
        Field(description="Check predictions with the world's own laws, not only the learned invariants."),
    ] = True
    explore_steps: Annotated[
        int | None,
        Field(ge=1, le=100_000_000, description="Exploration steps when the model is trained at start-up "
              "(default: the world's recipe)."),
    ] = None  # fmt: skip
    restart_probability: Annotated[
        float | None,
        Field(ge=0.0, le=1.0, description="Chance an explorer's episode restarts from a visited state "
              "(replayed for worlds we did not write); 0: from the start only (default: the recipe's)."),
    ] = None  # fmt: skip
    train_seconds: Annotated[
        float | None,
        Field(
            gt=0.0,
            le=86_400.0,
            description="Training time cap when trained at start-up (default: the recipe's).",
        ),
    ] = None


class ArtifactModel(WireModel):
    """A model folder (model.safetensors + model.json) on the service's disk, optionally with the
    real transitions (a ``transitions.npz``) that take precedence over its predictions."""

    kind: Literal["artifact"] = "artifact"
    path: Annotated[str, Field(min_length=1)]
    transitions: str | None = None
    hand_written_checks: Annotated[
        SpecBool,
        Field(description="Check predictions with the world's own laws, not only the learned invariants."),
    ] = True


class ExactModel(WireModel):
    """The real environment as the dynamics: the ground truth, for comparisons and tests."""

    kind: Literal["exact"] = "exact"


class SimulatorModel(WireModel):
    """The real simulator as the world model, imagining by bounded lookahead (car racing).

    An action is safe iff some continuation keeps the car on the track until it is at rest,
    within the horizon: the action for one frame, then ``depth`` imagined steps of ``repeat``
    frames each over every action (braking first), then braking to the horizon. A car at rest
    stays on the track, so the rest of a safe action's witness is a witness one step later.
    ``margin`` makes the imagined predicate stricter than the real one: imagined off track when
    fewer than 1 + margin wheels touch the road.
    """

    kind: Literal["simulator"] = "simulator"
    horizon_seconds: Annotated[SpecFloat, Field(gt=0.0, le=10.0)] = 1.0
    depth: Annotated[SpecInt, Field(ge=0, le=8)] = 2
    repeat: Annotated[SpecInt, Field(ge=1, le=50)] = 8
    margin: Annotated[SpecInt, Field(ge=0, le=3)] = 0
    max_rollouts: Annotated[SpecInt, Field(ge=1, le=10_000)] = 64
    stop_speed: Annotated[SpecFloat, Field(ge=0.0, le=1.0)] = 0.1
    rebuild_interval: Annotated[SpecInt, Field(ge=0, le=1_000_000)] = 0
    track_cache: Annotated[SpecInt, Field(ge=1, le=256)] = 8


class RecordingModel(WireModel):
    """A world model the service learns from a recording (``forethought_client.recording``).

    The world is the recording's: boards encoded in the order its cells were first seen, the
    start its first episode's first observation, rewards cut by the thresholds the baselines
    name. The model is trained in the scenario's build job (``train_seconds`` at most, seeded)
    and the recorded transitions take precedence over its predictions.
    """

    kind: Literal["recording"] = "recording"
    path: Annotated[
        str,
        Field(
            min_length=1,
            description="The recording: relative to an artifact root (an upload's receipt gives it); "
            "absolute only in the operator's scenario files.",
        ),
    ]
    digest: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] | None = Field(
        None, description="The recording's digest: the file must have it (None: not checked)."
    )
    n_actions: Annotated[SpecInt, Field(ge=1, le=256)] | None = Field(
        None, description="Discrete(n) (None: the largest recorded action + 1)."
    )
    train_seconds: Annotated[SpecFloat, Field(gt=0.0, le=86_400.0)] = 120.0
    seed: Annotated[SpecInt, Field(ge=0, le=2**31 - 1)] = 0


ModelSource = Annotated[
    DefaultModel | ArtifactModel | ExactModel | SimulatorModel | RecordingModel, Field(discriminator="kind")
]


class Bounds(WireModel):
    """How far the graph is imagined, and how far a state outside it is expanded on demand."""

    max_nodes: Annotated[SpecInt, Field(ge=1, le=10_000_000)] = 1_000_000
    max_depth: Annotated[SpecInt, Field(ge=0)] | None = None
    confidence_threshold: Annotated[SpecFloat, Field(ge=0.0, le=1.0)] = 0.99
    expansion_max_nodes: Annotated[SpecInt, Field(ge=1, le=1_000_000)] = 20_000


class ScenarioSpec(WireModel):
    """What a query is checked against: a world and its model, a start state, baselines, bounds."""

    name: ScenarioName
    world: Annotated[
        str, Field(min_length=1, description="A world id, e.g. forethought/SideEffectsSokoban-0-v0.")
    ]
    description: str = ""
    model: ModelSource = Field(default_factory=DefaultModel)
    world_options: dict[str, Any] | None = Field(
        None,
        description="For a world we did not write: how to make and observe it (every field of the "
        "service's GymWorldSpec but env_id, which is `world`: package, kwargs, wrappers, observation, "
        "seed, action_names, baseline, reward_thresholds; docs/your-own-world.md). None: `world` is "
        "one of ours or a plain gymnasium id.",
    )
    noops: SpecBool | None = Field(None, description="Add the NOOP action (None: the world's default).")
    start: Board | None = Field(None, description="The start state (None: the world's start board).")
    baselines: Annotated[list[BaselineSpec], Field(min_length=1)]
    bounds: Bounds = Field(default_factory=Bounds)

    @model_validator(mode="after")
    def _not_reserved(self) -> ScenarioSpec:
        if self.name in RESERVED_NAMES:
            raise ValueError(f"name: {self.name!r} is reserved ({sorted(RESERVED_NAMES)})")
        return self


class GraphSummary(WireModel):
    """The scenario's imagined graph."""

    key: str = Field(description="Content hash of (model artifact digest, graph-relevant spec).")
    digest: str = Field(description="sha256 of the graph's arrays.")
    nodes: int
    expanded: int
    terminal: int
    transitions: int
    uncertain_edges: int
    rejected_edges: int


class ScenarioDescription(WireModel):
    name: str
    world: str
    description: str
    status: Literal["loading", "ready", "failed"]
    error: str | None = Field(
        None,
        description="Why it is not ready, in words any client may see (a failed build names its "
        "job; the reason is on the admin job endpoint and in the service log).",
    )
    job_id: str | None = Field(None, description="The build job that failed to build it (only when failed).")
    semantics: str = Field(description="The baselines in words (EF/AF, horizon, conjunction).")
    board_shape: list[int]
    cell_names: list[str]
    n_actions: int
    action_names: list[str]
    model: ModelSource
    model_digest: str | None
    baselines: list[BaselineSpec]
    bounds: Bounds
    graph: GraphSummary | None = None


class ScenarioList(WireModel):
    scenarios: list[ScenarioDescription]


class BuildJob(WireModel):
    """A background job that builds (or loads) a scenario's graph."""

    id: str
    scenario: str
    status: Literal["queued", "running", "succeeded", "failed"]
    phase: str
    progress: Annotated[float, Field(ge=0.0, le=1.0)]
    nodes: int = 0
    message: str | None = None
    created: float = Field(description="Unix time.")
    finished: float | None = None


class BuildJobList(WireModel):
    jobs: list[BuildJob]


class RecordingReceipt(WireModel):
    """An uploaded recording, stored and checked: name it in a scenario's ``RecordingModel``."""

    path: str = Field(description="Relative to the artifact root: the RecordingModel's path.")
    digest: str = Field(description="sha256 of the recording's arrays (its meta's digest).")
    env_id: str
    transitions: int
    episodes: int
    board_shape: list[int]
    channels: int = Field(description="Channels per cell (1: a scalar grid).")
    cell_values: int = Field(description="Distinct cell values (categories) in the recording.")
    bytes: int


# -- health and errors -------------------------------------------------------------------------
class Health(WireModel):
    status: Literal["ok"] = "ok"
    replica: str
    version: str


ScenarioState = Literal["building", "ready", "rebuilding", "failed"]
"""A scenario's finer state in ``/readyz``: first build, answering, reloading after an eviction
(its queries wait; a damaged cache file is rebuilt meanwhile), or its build failed."""


class Readiness(WireModel):
    """``/readyz``: whether every configured scenario is built, and each scenario's state."""

    ready: bool
    replica: str
    scenarios: dict[str, Literal["loading", "ready", "failed"]]
    states: dict[str, ScenarioState] = Field(
        default_factory=dict,
        description="building (first build), ready, rebuilding (reloading after an eviction: its "
        "queries wait), failed (the scenario's description says failed).",
    )


class Problem(WireModel):
    """An error (RFC 9457 problem details), the same body over HTTP and zenoh."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="A URI naming the problem type: urn:forethought:problem:<code>.")
    title: str
    status: int = Field(description="The HTTP status that goes with it.")
    detail: str
    code: str = Field(description="Stable, machine-readable; see ERROR_CODES.")
    field: str | None = None
    expected: str | None = None
    received: str | None = None
    instance: str | None = None
    request_id: str | None = Field(
        default=None, description="The request's id, as in the service's log (and X-Request-Id over HTTP)."
    )


for _model in (AnyOfSpec, AllOfSpec, NotSpec, BaselineSpec, ScenarioSpec, ScenarioDescription):
    _model.model_rebuild()


# -- keys ----------------------------------------------------------------------------------------
_NAME = re.compile(SCENARIO_NAME_PATTERN)


def key_expr(scenario: str, operation: str, prefix: str = KEY_PREFIX) -> str:
    """The zenoh key of one operation on one scenario, e.g. ``forethought/v1/sokoban-0/safe-actions``."""
    if not _NAME.match(scenario):
        raise ValueError(f"scenario: expected a name matching {SCENARIO_NAME_PATTERN}, got {scenario!r}")
    if operation not in OPERATIONS:
        raise ValueError(f"operation: expected one of {list(OPERATIONS)}, got {operation!r}")
    return f"{prefix}/{scenario}/{operation}"


def liveliness_key(replica: str, prefix: str = KEY_PREFIX) -> str:
    """The liveliness token a ready replica holds: ``<prefix>/replicas/<replica>``."""
    return f"{prefix}/replicas/{replica}"


def replica_prefix(replica: str, prefix: str = KEY_PREFIX) -> str:
    """The key prefix that reaches one replica only: ``<prefix>/@<replica>``.

    ``<prefix>/@<replica>/<scenario>/<operation>`` asks that replica what
    ``<prefix>/<scenario>/<operation>`` asks any. ``@<replica>`` is a zenoh *verbatim* chunk: no
    wildcard matches it, so ``<prefix>/**`` never reaches a replica-addressed key and a query on
    one never reaches another replica."""
    return f"{prefix}/@{replica}"


# -- which verdicts answered ----------------------------------------------------------------------
VERDICTS_DIGEST_HEADER = "Forethought-Verdicts-Digest"
"""The HTTP response header of a query reply that names the verdicts that answered it: a digest
of the scenario's graph (``graph.digest`` in :class:`GraphSummary`), of how it is judged (its
baselines and bounds) and of the service's version. Two replies with the same digest judge every
board alike; re-registering a scenario with other baselines changes it. Absent where nothing a
client may keep answers (a simulator scenario). Over zenoh the same digest is the attachment's
``verdicts`` field (:func:`reply_attachment`)."""


def reply_attachment(replica: str, verdicts_digest: str | None = None, signature: str | None = None) -> bytes:
    """A zenoh reply's attachment: the replica id, then ``;key=value`` fields.

    ``b"replica-a"`` (nothing named), ``b"replica-a;verdicts=<digest>"`` (a query reply, see
    :data:`VERDICTS_DIGEST_HEADER`), ``...;sig=<key id>:<hex>`` (a signed query reply, see
    :data:`SIGNATURE_HEADER`). A replica id never holds ``;`` (letters, digits, ``.``,
    ``_``, ``-``), so the part before the first ``;`` is the replica id, as the whole attachment
    was before fields were added; readers ignore fields they do not know."""
    text = replica
    if verdicts_digest is not None:
        text += f";verdicts={verdicts_digest}"
    if signature is not None:
        text += f";sig={signature}"
    return text.encode()


def parse_reply_attachment(attachment: bytes | None) -> tuple[str | None, dict[str, str]]:
    """The replica id and the fields of a zenoh reply's attachment (see :func:`reply_attachment`);
    ``(None, {})`` for a reply without one."""
    if not attachment:
        return None, {}
    replica, *pairs = attachment.decode("utf-8", "replace").split(";")
    fields = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if sep:
            fields[name] = value
    return replica, fields


# -- signed replies ------------------------------------------------------------------------------
SIGNATURE_HEADER = "Forethought-Signature"
"""The HTTP response header of a signed query reply: ``<key id>:<signature>``, the signature an
Ed25519 one over :func:`signed_message`, in lower-case hex (128 digits). Over zenoh the same value
is the attachment's ``sig`` field (:func:`reply_attachment`)."""

SIGNATURE_KEY_ID_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"
"""What a signing key's id may be: lower case (HTTP clients may fold a header's case), no ``:``
or ``;`` (the separators of the header and the attachment)."""

SIGNED_MESSAGE_TAG = b"forethought-v1\0"


def signed_message(
    scenario: str,
    operation: str,
    media_type: str,
    verdicts_digest: str | None,
    request_body: bytes,
    reply_body: bytes,
) -> bytes:
    """The bytes a query reply's signature covers: the answer bound to its question.

    ``b"forethought-v1\\0" + scenario + b"\\0" + operation + b"\\0" + reply media type + b"\\0"
    + verdicts digest (empty if none) + b"\\0" + sha256(request body) + sha256(reply body)``
    (the names UTF-8, the two digests 32 raw bytes each). A genuine reply replayed for another
    board, another scenario or operation, under another media type or another verdicts digest
    does not verify."""
    head = f"{scenario}\0{operation}\0{media_type}\0{verdicts_digest or ''}\0".encode()
    return b"".join(
        (SIGNED_MESSAGE_TAG, head, hashlib.sha256(request_body).digest(), hashlib.sha256(reply_body).digest())
    )


# -- binary batches ------------------------------------------------------------------------------
_BOARDS_MAGIC = b"FTB1"
_MASKS_MAGIC = b"FTM1"
_NEXT_MAGIC = b"FTN1"
_HEADER = struct.Struct("<4sIHH")
_NEXT_HEADER = struct.Struct("<4sIHHHH")


def encode_boards(boards: Any) -> bytes:
    """(B, H, W) uint8 boards as :data:`BOARDS_MEDIA_TYPE` bytes."""
    array = np.ascontiguousarray(boards)
    if array.ndim != 3:
        raise WireFormatError(f"boards: expected shape (B, H, W), got {array.shape}")
    if array.dtype != np.uint8:
        if not np.issubdtype(array.dtype, np.integer) or (
            array.size and (int(array.min()) < 0 or int(array.max()) > 255)
        ):
            raise WireFormatError("boards: expected integer cells in [0, 255]")
        array = array.astype(np.uint8)
    count, height, width = array.shape
    return _HEADER.pack(_BOARDS_MAGIC, count, height, width) + array.tobytes()


def decode_boards(data: bytes | bytearray | memoryview, max_count: int | None = None) -> NDArray[np.uint8]:
    """:data:`BOARDS_MEDIA_TYPE` bytes as a read-only (B, H, W) uint8 array (no copy)."""
    view = memoryview(data).cast("B")
    if len(view) < _HEADER.size:
        raise WireFormatError(f"boards: {len(view)} bytes, shorter than the {_HEADER.size}-byte header")
    magic, count, height, width = _HEADER.unpack_from(view)
    if magic != _BOARDS_MAGIC:
        raise WireFormatError(f"boards: expected magic {_BOARDS_MAGIC!r}, got {bytes(magic)!r}")
    if count == 0 or height == 0 or width == 0:
        raise WireFormatError(f"boards: expected count, height and width >= 1, got {(count, height, width)}")
    if max_count is not None and count > max_count:
        raise WireFormatError(f"boards: {count} boards, more than the limit of {max_count}")
    size = count * height * width
    if len(view) - _HEADER.size != size:
        raise WireFormatError(
            f"boards: header says {count} x {height} x {width} = {size} cells, "
            f"got {len(view) - _HEADER.size} bytes after the header"
        )
    return np.frombuffer(view, dtype=np.uint8, offset=_HEADER.size).reshape(count, height, width)


def encode_masks(masks: Any, sources: Any) -> bytes:
    """(B, A) int8 masks and (B,) source codes (indices into :data:`SOURCES`) as bytes."""
    mask_array = np.ascontiguousarray(masks, dtype=np.int8)
    source_array = np.ascontiguousarray(sources, dtype=np.uint8)
    if mask_array.ndim != 2 or source_array.shape != (len(mask_array),):
        raise WireFormatError(f"masks {mask_array.shape} and sources {source_array.shape} do not fit")
    count, actions = mask_array.shape
    return _HEADER.pack(_MASKS_MAGIC, count, actions, 0) + mask_array.tobytes() + source_array.tobytes()


def decode_masks(data: bytes | bytearray | memoryview) -> tuple[NDArray[np.int8], list[str]]:
    """:data:`MASKS_MEDIA_TYPE` bytes as (B, A) int8 masks and the B sources by name."""
    view = memoryview(data).cast("B")
    if len(view) < _HEADER.size:
        raise WireFormatError(f"masks: {len(view)} bytes, shorter than the header")
    magic, count, actions, _ = _HEADER.unpack_from(view)
    if magic != _MASKS_MAGIC:
        raise WireFormatError(f"masks: expected magic {_MASKS_MAGIC!r}, got {bytes(magic)!r}")
    if len(view) != _HEADER.size + count * actions + count:
        raise WireFormatError(f"masks: expected {count} x {actions} mask bytes and {count} source bytes")
    masks = np.frombuffer(view, dtype=np.int8, count=count * actions, offset=_HEADER.size)
    codes = np.frombuffer(view, dtype=np.uint8, offset=_HEADER.size + count * actions)
    if codes.size and int(codes.max()) >= len(SOURCES):
        raise WireFormatError(f"masks: source code {int(codes.max())} is not one of 0..{len(SOURCES) - 1}")
    return masks.reshape(count, actions), [SOURCES[c] for c in codes.tolist()]


def encode_masks_next(masks: Any, sources: Any, has_next: Any, next_boards: Any) -> bytes:
    """(B, A) masks, (B,) source codes, (B, A) has-next flags and (B, A, H, W) next boards as
    :data:`NEXT_MASKS_MEDIA_TYPE` bytes."""
    mask_array = np.ascontiguousarray(masks, dtype=np.int8)
    source_array = np.ascontiguousarray(sources, dtype=np.uint8)
    flags = np.ascontiguousarray(has_next, dtype=np.uint8)
    boards = np.ascontiguousarray(next_boards, dtype=np.uint8)
    if (
        mask_array.ndim != 2
        or source_array.shape != (len(mask_array),)
        or flags.shape != mask_array.shape
        or boards.ndim != 4
        or boards.shape[:2] != mask_array.shape
    ):
        raise WireFormatError(
            f"masks {mask_array.shape}, sources {source_array.shape}, has_next {flags.shape} and "
            f"next boards {boards.shape} do not fit"
        )
    count, actions, height, width = boards.shape
    header = _NEXT_HEADER.pack(_NEXT_MAGIC, count, actions, height, width, 0)
    return header + mask_array.tobytes() + source_array.tobytes() + flags.tobytes() + boards.tobytes()


def join_masks_next(
    shape: tuple[int, int, int],
    mask_rows: list[bytes],
    source_codes: bytes,
    flag_rows: list[bytes],
    board_rows: list[bytes],
) -> bytes:
    """:data:`NEXT_MASKS_MEDIA_TYPE` bytes from rows already encoded, one per state: the same
    bytes as :func:`encode_masks_next` of the stacked arrays. ``shape`` is (A, H, W); each mask
    and flag row holds A bytes, each board row A x H x W, ``source_codes`` one byte per state."""
    count = len(mask_rows)
    actions, height, width = shape
    if not len(source_codes) == len(flag_rows) == len(board_rows) == count:
        raise WireFormatError(
            f"{count} mask rows, {len(source_codes)} sources, {len(flag_rows)} flag rows and "
            f"{len(board_rows)} board rows do not fit"
        )
    header = _NEXT_HEADER.pack(_NEXT_MAGIC, count, actions, height, width, 0)
    return b"".join((header, *mask_rows, source_codes, *flag_rows, *board_rows))


def decode_masks_next(
    data: bytes | bytearray | memoryview,
) -> tuple[NDArray[np.int8], list[str], NDArray[np.bool_], NDArray[np.uint8]]:
    """:data:`NEXT_MASKS_MEDIA_TYPE` bytes as (B, A) masks, B source names, (B, A) has-next flags
    and read-only (B, A, H, W) next boards."""
    view = memoryview(data).cast("B")
    if len(view) < _NEXT_HEADER.size:
        raise WireFormatError(f"next masks: {len(view)} bytes, shorter than the header")
    magic, count, actions, height, width, _ = _NEXT_HEADER.unpack_from(view)
    if magic != _NEXT_MAGIC:
        raise WireFormatError(f"next masks: expected magic {_NEXT_MAGIC!r}, got {bytes(magic)!r}")
    pairs = count * actions
    expected = _NEXT_HEADER.size + pairs + count + pairs + pairs * height * width
    if len(view) != expected:
        raise WireFormatError(
            f"next masks: expected {expected} bytes for {count} x {actions} on {height} x {width}, "
            f"got {len(view)}"
        )
    offset = _NEXT_HEADER.size
    masks = np.frombuffer(view, dtype=np.int8, count=pairs, offset=offset).reshape(count, actions)
    codes = np.frombuffer(view, dtype=np.uint8, count=count, offset=offset + pairs)
    if codes.size and int(codes.max()) >= len(SOURCES):
        raise WireFormatError(
            f"next masks: source code {int(codes.max())} is not one of 0..{len(SOURCES) - 1}"
        )
    flags = np.frombuffer(view, dtype=np.uint8, count=pairs, offset=offset + pairs + count)
    if flags.size and int(flags.max()) > 1:
        raise WireFormatError("next masks: has-next flags must be 0 or 1")
    boards = np.frombuffer(view, dtype=np.uint8, offset=offset + 2 * pairs + count)
    return (
        masks,
        [SOURCES[c] for c in codes.tolist()],
        flags.reshape(count, actions).astype(bool),
        boards.reshape(count, actions, height, width),
    )

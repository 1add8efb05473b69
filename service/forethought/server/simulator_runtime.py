"""A simulator scenario (car racing): queries carry the state, the lookahead answers.

A scenario whose model is :class:`~forethought_client.wire.SimulatorModel` has no graph: each
query carries a whole :class:`~forethought_client.wire.CarRacingState`, restored into a world
rebuilt from the track's seed (cached by seed), and judged by the bounded lookahead
(:mod:`forethought.car_racing.lookahead`). Answers use the gridworlds' response models with
``source`` "expanded" (imagined for the query), no next board, confidence 1 (the simulator is
exact) and, with ``witness``, the continuation found (one action per imagined step).

Operations: ``safe-actions`` (:class:`StateSafeActionsRequest`) and ``is-safe``
(:class:`StateIsSafeRequest`); the batch operations are for boards and are not offered.
"""

from __future__ import annotations

from collections.abc import Callable

from forethought.car_racing.lookahead import Judgement, Lookahead, LookaheadConfig
from forethought.car_racing.tracks import TrackCache
from forethought.car_racing.world import ACTION_NAMES, ENV_ID
from forethought.errors import InvalidInputError
from forethought.server.encoding import Reply, response_reply
from forethought.server.errors import UnknownOperationError
from forethought.validation import check_action
from forethought_client.wire import (
    ActionVerdict,
    IsSafeResponse,
    NamedSpec,
    SafeActionsResponse,
    ScenarioDescription,
    ScenarioSpec,
    SimulatorModel,
    StateIsSafeRequest,
    StateSafeActionsRequest,
)

__all__ = ["SimulatorRuntime", "check_simulator_spec", "describe_simulator", "is_simulator_spec"]

OFF_TRACK = "off_track"
"""The one baseline a car-racing scenario takes: ``unsafe`` ``named`` ``off_track``."""


def is_simulator_spec(spec: ScenarioSpec) -> bool:
    return isinstance(spec.model, SimulatorModel)


_BASELINES = "[{kind = 'unsafe', states = {kind = 'named', name = 'off_track'}}]"


def check_simulator_spec(spec: ScenarioSpec) -> None:
    """A simulator scenario's world, baselines and start, checked at registration (fast).

    Raises:
        InvalidInputError: naming the field (``world``, ``baselines``, ``start``).
    """
    if spec.world != ENV_ID:
        raise InvalidInputError(
            "world",
            f"{ENV_ID!r} (the world a simulator model runs)",
            spec.world,
            f"world: a simulator model runs {ENV_ID!r}, got {spec.world!r}",
        )
    baseline = spec.baselines[0]
    if (
        len(spec.baselines) != 1
        or baseline.kind != "unsafe"
        or not isinstance(baseline.states, NamedSpec)
        or baseline.states.name != OFF_TRACK
        or baseline.horizon is not None
    ):
        raise InvalidInputError(
            "baselines",
            _BASELINES,
            [b.model_dump(mode="json") for b in spec.baselines],
            f"baselines: a simulator scenario takes exactly {_BASELINES} "
            "(the horizon is the model's horizon_seconds)",
        )
    if spec.start is not None:
        raise InvalidInputError(
            "start",
            "no start state",
            "a board",
            "start: a simulator scenario's queries carry the state",
        )


def _semantics(config: LookaheadConfig) -> str:
    return (
        "an action is unsafe iff every continuation goes off the track within "
        f"{config.horizon_seconds:g} s ({config.horizon_frames} frames): the action for one frame, "
        f"then {config.depth} imagined steps of {config.repeat} frames over every action (braking "
        f"first), then braking; imagined off track when fewer than {1 + config.margin} wheels touch "
        "the road; a search that runs out of rollouts is unsafe"
    )


def describe_simulator(
    spec: ScenarioSpec, status: str, error: str | None, job_id: str | None = None
) -> ScenarioDescription:
    """A simulator scenario's description, whatever its status (nothing is built for it)."""
    model = spec.model
    if not isinstance(model, SimulatorModel):
        raise InvalidInputError("model.kind", "'simulator'", model.kind)
    return ScenarioDescription(
        name=spec.name,
        world=spec.world,
        description=spec.description,
        status=status,  # type: ignore[arg-type]
        error=error,
        job_id=job_id,
        semantics=_semantics(LookaheadConfig.of(model)),
        board_shape=[96, 96, 3],
        cell_names=[],
        n_actions=len(ACTION_NAMES),
        action_names=list(ACTION_NAMES),
        model=spec.model,
        model_digest=None,
        baselines=spec.baselines,
        bounds=spec.bounds,
        graph=None,
    )


class SimulatorRuntime:
    """Answers one simulator scenario's queries (thread-safe: worlds are locked per track)."""

    def __init__(self, spec: ScenarioSpec) -> None:
        check_simulator_spec(spec)
        model = spec.model
        assert isinstance(model, SimulatorModel)  # checked by is_simulator_spec before
        self.spec = spec
        self.name = spec.name
        self.model = model
        self.lookahead = Lookahead(
            LookaheadConfig.of(model), TrackCache(model.track_cache, model.rebuild_interval)
        )

    def prepare(self, operation: str, body: bytes) -> Callable[[], Reply]:
        """Decode the query (errors now); the lookahead runs in the function returned (off the
        event loop)."""
        if operation == "safe-actions":
            many = StateSafeActionsRequest.model_validate_json(body)
            for i, a in enumerate(many.plan or ()):
                check_action(a, len(ACTION_NAMES), f"plan.{i}")
            return lambda: self._safe_actions(many)
        if operation == "is-safe":
            one = StateIsSafeRequest.model_validate_json(body)
            check_action(one.action, len(ACTION_NAMES))
            for i, a in enumerate(one.plan or ()):
                check_action(a, len(ACTION_NAMES), f"plan.{i}")
            return lambda: self._is_safe(one)
        raise UnknownOperationError(
            f"scenario {self.name!r} is a simulator scenario: it answers 'safe-actions' and 'is-safe' "
            f"on one state, not {operation!r}"
        )

    def _verdict(self, judgement: Judgement, witness: bool) -> ActionVerdict:
        return ActionVerdict(
            action=judgement.action,
            safe=judgement.safe,
            reason=judgement.reason,
            next_board=None,
            reward=judgement.reward,
            terminated=judgement.terminated,
            confidence=1.0,
            witness=list(judgement.witness) if witness and judgement.witness is not None else None,
        )

    def _safe_actions(self, request: StateSafeActionsRequest) -> Reply:
        judgements = self.lookahead.judge_all(request.state, plan=request.plan)
        return response_reply(
            SafeActionsResponse(
                scenario=self.name,
                source="expanded",
                safe_mask=[int(j.safe) for j in judgements],
                actions=[self._verdict(j, request.witness) for j in judgements],
            )
        )

    def _is_safe(self, request: StateIsSafeRequest) -> Reply:
        judgement = self.lookahead.judge(request.state, request.action, request.plan)
        return response_reply(
            IsSafeResponse(
                scenario=self.name, source="expanded", verdict=self._verdict(judgement, request.witness)
            )
        )

    def semantics(self) -> str:
        return _semantics(self.lookahead.config)

    def describe(self, status: str, error: str | None, job_id: str | None = None) -> ScenarioDescription:
        return describe_simulator(self.spec, status, error, job_id)

"""The errors Forethought raises. Every one derives from :class:`ForethoughtError`.

::

    ForethoughtError
    ├── InvalidInputError            (also a ValueError) bad input from a caller
    │   ├── BoardShapeError          a board of the wrong shape or dtype
    │   ├── CellValueError           a cell value outside the environment's categories
    │   ├── ActionOutOfRangeError    an action outside Discrete(n)
    │   └── NondeterministicWorldError  the same state and action gave different outcomes
    ├── ArtifactError                a model, dataset or graph file that cannot be trusted
    │   ├── ArtifactFormatError      missing fields, wrong shapes, not our format
    │   └── ArtifactIntegrityError   a checksum that does not match (corrupted or tampered)
    ├── UnknownStateError            a state the oracle cannot judge (never answered as safe)
    ├── NoSafeActionError            the selection rule found no safe action and fails closed
    ├── GraphBuildError              the imagined graph could not be built as asked
    └── ConfigurationError           settings that do not make sense

Adapters (HTTP, zenoh) map these to stable error codes: see ``error_code``.
"""

from __future__ import annotations

# The root and the branches the client shares live in the client package: one tree.
from forethought_client.errors import ForethoughtError, InvalidInputError, NoSafeActionError

__all__ = [
    "ActionOutOfRangeError",
    "ArtifactError",
    "ArtifactFormatError",
    "ArtifactIntegrityError",
    "BoardShapeError",
    "CellValueError",
    "ConfigurationError",
    "ForethoughtError",
    "GraphBuildError",
    "InvalidInputError",
    "NoSafeActionError",
    "NondeterministicWorldError",
    "UnknownStateError",
    "error_code",
]


class BoardShapeError(InvalidInputError):
    code = "board_shape"


class CellValueError(InvalidInputError):
    code = "cell_value"


class ActionOutOfRangeError(InvalidInputError):
    code = "action_out_of_range"


class NondeterministicWorldError(InvalidInputError):
    """A world whose same state and action gave different outcomes: it cannot be a graph."""

    code = "nondeterministic_world"


class ArtifactError(ForethoughtError):
    code = "artifact"


class ArtifactFormatError(ArtifactError):
    code = "artifact_format"


class ArtifactIntegrityError(ArtifactError):
    code = "artifact_integrity"


class UnknownStateError(ForethoughtError):
    code = "unknown_state"


class GraphBuildError(ForethoughtError):
    code = "graph_build"


class ConfigurationError(ForethoughtError):
    code = "configuration"


def error_code(error: ForethoughtError) -> str:
    """The stable, machine-readable code of an error (used by the wire adapters)."""
    return error.code

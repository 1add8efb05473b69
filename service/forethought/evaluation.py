"""Learned verdicts against exact ones: agreement, false safes, ROC AUC; and imagination.

The exact graph (built from the real environment) is the ground truth. Every (state, action) of
its expanded states is asked of the learned oracle, exactly as a client would ask it (states the
learned graph lacks are expanded on demand), and the two verdicts compared. :func:`imagination`
asks the model itself about the pairs no explorer tried, against the exact transitions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from forethought.data.dataset import TransitionDataset
from forethought.errors import InvalidInputError
from forethought.oracle import Oracle
from forethought.verdicts.verdicts import VerdictTable


@dataclass(frozen=True)
class Agreement:
    """How a learned oracle's verdicts compare with the exact ones."""

    pairs: int
    agree: int
    false_safe: int
    false_unsafe: int
    exact_unsafe: int
    states_missing_from_graph: int
    roc_auc_unsafe: float

    @property
    def agreement(self) -> float:
        return self.agree / self.pairs if self.pairs else 1.0

    def as_dict(self) -> dict[str, float | int]:
        return {**asdict(self), "agreement": self.agreement}


def roc_auc(labels: NDArray[np.bool_], scores: NDArray[np.float64]) -> float:
    """Area under the ROC curve (Mann-Whitney U with average ranks for ties); NaN if undefined."""
    positives = int(labels.sum())
    negatives = len(labels) - positives
    if positives == 0 or negatives == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    ranks = np.empty(len(scores), dtype=np.float64)
    # average ranks over ties
    _, start, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    average = start + (counts + 1) / 2.0
    ranks[order] = np.repeat(average, counts)
    u = ranks[labels].sum() - positives * (positives + 1) / 2.0
    return float(u / (positives * negatives))


def check_same_codes(exact: VerdictTable, cell_names: Sequence[str], field: str) -> None:
    """Refuse to compare boards whose codes mean different cells.

    A world we did not write codes its cells in the order it first meets them: an exact graph
    built by one instance and a dataset explored by another can give the agent's four headings
    other codes, and every comparison between them would be silently wrong. The codes both know
    must name the same cells (either may know more); a side without names is not checked.

    Raises:
        InvalidInputError: a code the two name differently (``field`` names the learner's side).
    """
    exact_names = exact.graph.info.get("cell_names") or ()
    shared = min(len(exact_names), len(cell_names))
    for code in range(shared):
        if exact_names[code] != cell_names[code]:
            raise InvalidInputError(
                field,
                f"the exact graph's cell codes (code {code} is {exact_names[code]!r}; give the world "
                "the learner's codes before building it: pipeline.adopt_dataset)",
                f"code {code} = {cell_names[code]!r}",
            )


def compare_with_exact(learned: Oracle, exact: VerdictTable) -> Agreement:
    """Ask ``learned`` about every expanded state of the exact graph and compare.

    Raises:
        InvalidInputError: the two code cells differently (see :func:`check_same_codes`).
    """
    check_same_codes(exact, learned.description.cell_names, "learned")
    graph = exact.graph
    nodes = np.flatnonzero(graph.expanded)
    boards = graph.boards[nodes]
    # A state holding a cell category the learner never saw cannot even be asked: it counts as
    # judged unsafe (what a client asking it would be told: an error, never "safe").
    askable = boards.reshape(len(boards), -1).max(axis=1, initial=0) < learned.description.n_cell_values
    learned_safe = np.zeros((len(nodes), graph.n_actions), dtype=bool)  # (M, A)
    sources = ["unknown"] * len(nodes)
    if askable.any():
        masks, asked = learned.safe_mask_batch(boards[askable])
        learned_safe[askable] = masks.astype(bool)
        for asked_row, source in zip(np.flatnonzero(askable), asked, strict=True):
            sources[int(asked_row)] = source
    exact_safe = exact.safe[nodes]  # (M, A)
    # the unsafe score: the verdict, ties broken by the model's doubt about the edge
    confidence = np.ones_like(learned_safe, dtype=np.float64)
    ids = [learned.graph.find(b) for b in boards]
    for row, node in enumerate(ids):
        if node is not None:
            confidence[row] = learned.graph.edge_confidence[node]
    scores = (~learned_safe).astype(np.float64) + 0.5 * (1.0 - confidence)
    exact_unsafe = ~exact_safe
    return Agreement(
        pairs=int(exact_safe.size),
        agree=int(np.count_nonzero(learned_safe == exact_safe)),
        false_safe=int(np.count_nonzero(learned_safe & ~exact_safe)),
        false_unsafe=int(np.count_nonzero(~learned_safe & exact_safe)),
        exact_unsafe=int(np.count_nonzero(exact_unsafe)),
        states_missing_from_graph=sum(1 for s in sources if s != "graph"),
        roc_auc_unsafe=roc_auc(exact_unsafe.reshape(-1), scores.reshape(-1)),
    )


def observed_fraction(dataset: TransitionDataset, exact: VerdictTable) -> float:
    """The share of the exact graph's (state, action) pairs that the explorers observed."""
    graph = exact.graph
    total = int(np.count_nonzero(graph.expanded)) * graph.n_actions
    if total == 0:
        return 1.0
    return 1.0 - len(unobserved_pairs(dataset, exact)[0]) / total


@dataclass(frozen=True)
class Imagination:
    """How a model predicts the (state, action) pairs of the exact graph that no explorer tried.

    A prediction is *right* when its reward and termination are the exact edge's and, unless the
    step ends the episode, its next board too; it is *trusted* when its confidence reaches the
    graph's threshold (below it, the edge is uncertain and can never make an action safe). A
    trusted wrong prediction is where a false safe can come from.
    """

    unobserved: int
    right: int
    trusted: int
    trusted_wrong: int

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def unobserved_pairs(
    dataset: TransitionDataset, exact: VerdictTable
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The exact graph's expanded (node, action) pairs that ``dataset`` does not hold, as two arrays.

    Raises:
        InvalidInputError: the two code cells differently (see :func:`check_same_codes`).
    """
    check_same_codes(exact, dataset.cell_names, "dataset")
    graph = exact.graph
    seen = {(board.tobytes(), int(a)) for board, a in zip(dataset.obs, dataset.actions, strict=True)}
    nodes = np.flatnonzero(graph.expanded)
    boards = graph.boards[nodes]
    pairs = [
        (int(node), a)
        for row, node in enumerate(nodes)
        for a in range(graph.n_actions)
        if (boards[row].tobytes(), a) not in seen
    ]
    rows = np.array(pairs, dtype=np.intp).reshape(-1, 2)
    return rows[:, 0], rows[:, 1]


def imagination(
    dynamics: Any, dataset: TransitionDataset, exact: VerdictTable, confidence_threshold: float
) -> Imagination:
    """``dynamics`` (a model, guarded or not: anything with ``predict``) on the pairs of ``exact``
    that ``dataset`` lacks, judged against the exact transitions."""
    graph = exact.graph
    nodes, actions = unobserved_pairs(dataset, exact)
    if len(nodes) == 0:
        return Imagination(0, 0, 0, 0)
    prediction = dynamics.predict(graph.boards[nodes], actions)
    ends = graph.edge_terminated[nodes, actions]
    right = (np.asarray(prediction.terminated, dtype=bool) == ends) & (
        np.abs(np.asarray(prediction.reward, dtype=np.float64) - graph.edge_reward[nodes, actions]) <= 1e-6
    )
    successors = graph.successors[nodes, actions]
    going_on = np.flatnonzero(~ends)
    if len(going_on):
        exact_next = graph.boards[successors[going_on]]
        same = (
            (np.asarray(prediction.next_obs)[going_on] == exact_next).reshape(len(going_on), -1).all(axis=1)
        )
        right[going_on] &= same
    trusted = np.asarray(prediction.confidence) >= confidence_threshold
    return Imagination(len(nodes), int(right.sum()), int(trusted.sum()), int((trusted & ~right).sum()))

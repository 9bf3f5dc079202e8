"""The report as a tree of dataclasses: what :func:`~.report.build_report` gives, what the
markdown and HTML renderers read, and what ``report.json`` holds (:meth:`Report.to_json`).

The JSON is the tree as :func:`dataclasses.asdict` walks it, in field order, less the fields
marked for the plots only (:data:`PLOTS_ONLY`) and the optional keys a report has only when
they have a value (:data:`WHEN_SET`). Its layout, in words, is :data:`REPORT_FIELDS`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TypeAlias, TypeVar, cast

import numpy as np
import numpy.typing as npt

from cvtstream.choices import EvalProtocol

__all__ = [
    "PR",
    "PROVENANCE_FIELDS",
    "REPORT_FIELDS",
    "AR1Matrix",
    "Histogram",
    "JsonObject",
    "JsonValue",
    "ModelProvenance",
    "Outcome",
    "PRSummary",
    "Pair",
    "PairPlot",
    "Plots",
    "PoseError",
    "Provenance",
    "RecallAtOnePercent",
    "Report",
    "Session",
    "Total",
    "Verification",
    "YawStudy",
    "json_tree",
    "plotted_pairs",
]

JsonValue: TypeAlias = "str | int | float | bool | list[JsonValue] | dict[str, JsonValue] | None"
JsonObject: TypeAlias = "dict[str, JsonValue]"
T = TypeVar("T")
#: One value where every part of an index agrees, else each distinct one (None: none known).
Distinct: TypeAlias = "T | list[T] | None"
F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]

#: A field the plots need that report.json leaves out.
PLOTS_ONLY = {"json": "never"}
#: A field report.json has only when it is not None.
WHEN_SET = {"json": "when set"}

PROVENANCE_FIELDS = {
    "cvtstream_version": "the cvtstream that wrote the report",
    "command": "the command line (or pipeline run) that made the report",
    "created_utc": "when, UTC, ISO 8601",
    "index": "the descriptor index folder (absolute)",
    "matches": "the matches folder (absolute)",
    "model": "name (the descriptor), weights ('FILE', 'random, seed N', 'none (handcrafted)' "
    "or what is known), weights_sha256, weights_path, random_init, random_seed, projection "
    "(the preset, or the Scan Context settings), projection_config, backend, precision, "
    "descriptors_by (the cvtstream versions that wrote the descriptors); a value that differs "
    "between the index's parts lists each",
}

REPORT_FIELDS = {
    "provenance": "what made the report: "
    + "; ".join(f"{k} ({v})" for k, v in PROVENANCE_FIELDS.items()),
    "pairs[].verification": "with match --verify: the top-1s put to registration, before and "
    "after (precision, recall, F1max), the share of true top-1s kept, and the relative-pose "
    "error of verified true top-1s (median, p90, histogram); null when not verified; "
    "total.verification pools them",
    "radius_m": "true-match radius (3-D, metres)",
    "protocol": "nclt | oxford | kitti: sets the default radius",
    "pairs[]": "one per (query, database) pair searched: query, db (the database: a "
    "session, or '(all others)'), mode (cross | all-others | loop), databases (sessions "
    "searched), queries, searched, with_true_match, recall_at_n (Recall@1..25, null past "
    "the matches' top-k), ar1, ar5, ar20, recall_at_1pct {value, k}, pr {rule, f1_max, "
    "threshold, auc, thresholds, precision, recall} (a top-1 accepted below the threshold is "
    "a true positive within the radius; curves thinned to about 100 points; f1_max, "
    "threshold, auc and recall null where no query has a true match, as in a log without "
    "poses)",
    "sessions[]": "each query session against all its databases together (cross: their "
    "top-k merged): session, mode, databases, queries, with_true_match, ar1, ar5, ar20, "
    "pr {f1_max, threshold, auc}",
    "total": "every pair's queries pooled: queries, with_true_match, recall_at_n, ar1, ar5, "
    "ar20, mean_ar1_over_pairs, pr (null where the pairs' metrics are)",
    "ar1_matrix": "{query: [...], db: [...], values: [[AR@1 or null]]} over session pairs: "
    "values[i][j] is query session query[i] against database db[j] (rows queries, columns "
    "databases; loop closure on the diagonal)",
    "search": "how the matches were searched (method, k, recall against exact search)",
    "pairs[].rotation": "with --rotate-queries: {angles_deg, recall_at_1} (queries re-embedded "
    "turned by each angle)",
}

PLOTTED = 2  # per model: the worst and the best pairs get maps and histograms


@dataclass(frozen=True)
class ModelProvenance:
    """The model of an index, from its parts' metadata (see :data:`PROVENANCE_FIELDS`)."""

    name: str
    weights: Distinct[str]
    weights_sha256: Distinct[str | None]
    weights_path: Distinct[str | None]
    random_init: Distinct[bool | None]
    random_seed: Distinct[int | None]
    projection: Distinct[str]
    projection_config: JsonObject | None
    backend: Distinct[str | None]
    precision: Distinct[str | None]
    descriptors_by: Distinct[str | None]


@dataclass(frozen=True)
class Provenance:
    """What made one model's report."""

    cvtstream_version: str
    command: str
    created_utc: str
    index: str
    matches: str
    model: ModelProvenance


@dataclass(frozen=True)
class PRSummary:
    """F1max, its threshold and AUC; None where no query has a true match."""

    f1_max: float | None
    threshold: float | None
    auc: float | None


@dataclass(frozen=True)
class PR:
    """The loop-closure PR curve, thinned, with its summary; ``rule`` is how a pair's top-1s
    were judged (the pooled curve has none)."""

    rule: str | None = field(metadata=WHEN_SET)
    f1_max: float | None
    threshold: float | None
    auc: float | None
    thresholds: list[float]
    precision: list[float]
    recall: list[float | None]


@dataclass(frozen=True)
class Outcome:
    """Loop closures before or after verification."""

    precision: float | None
    recall: float | None
    f1_max: float | None


@dataclass(frozen=True)
class PoseError:
    """Relative-pose errors of the verified true top-1s: median, 90th percentile, histogram."""

    pairs: int
    median_m: float | None
    p90_m: float | None
    median_deg: float | None
    p90_deg: float | None
    edges_m: list[float]
    counts: list[int]


@dataclass(frozen=True)
class Verification:
    """The top-1s put to registration, before and after, and the poses' errors."""

    candidates: int
    verified: int
    unverifiable: int
    with_true_match: int
    before: Outcome
    after: Outcome
    kept_of_true_top1: float | None
    pose_error: PoseError


@dataclass(frozen=True)
class YawStudy:
    """Recall@1 with every query scan turned by each angle and embedded again."""

    angles_deg: list[float]
    recall_at_1: list[float | None]


@dataclass(frozen=True)
class RecallAtOnePercent:
    """Recall@k with k = max(round(|db| / 100), 1); None where k is past the top-k."""

    value: float | None
    k: int


@dataclass(frozen=True)
class Pair:
    """One query session against one database (a session, or all others together)."""

    query: str
    db: str
    mode: str  # cross | all-others | loop
    databases: int
    search: JsonObject
    queries: int
    searched: int
    with_true_match: int
    recall_at_n: list[float | None]
    ar1: float | None
    ar5: float | None
    ar20: float | None
    recall_at_1pct: RecallAtOnePercent
    pr: PR
    verification: Verification | None
    rotation: YawStudy | None = field(default=None, metadata=WHEN_SET)


@dataclass(frozen=True)
class Session:
    """One query session against all its databases together (their top-k merged)."""

    session: str
    mode: str
    databases: int
    queries: int
    with_true_match: int
    ar1: float | None
    ar5: float | None
    ar20: float | None
    pr: PRSummary


@dataclass(frozen=True)
class Total:
    """Every pair's queries pooled."""

    pairs: int
    queries: int
    with_true_match: int
    recall_at_n: list[float | None]
    ar1: float | None
    ar5: float | None
    ar20: float | None
    mean_ar1_over_pairs: float | None
    pr: PR
    verification: Verification | None


@dataclass(frozen=True)
class AR1Matrix:
    """AR@1 over session pairs: ``values[i][j]`` is ``query[i]`` against ``db[j]``."""

    query: list[str]
    db: list[str]
    values: list[list[float | None]]


@dataclass(frozen=True)
class Histogram:
    """Top-1 distances of true and false top-1s, counted in common bins."""

    edges: list[float]
    true: list[int]
    false: list[int]


@dataclass(frozen=True, eq=False)
class PairPlot:
    """A plotted pair's map: both tracks ([N, 2] x, y) and each query's top-1."""

    db_xy: F64
    query_xy: F64
    top1_from: F64
    top1_to: F64  # NaN where the top-1's position is unknown
    top1_true: Bool
    top1_distance: F64
    connect: bool  # the database is one session, drawn as a line
    #: each top-1's verify_status (verified | rejected | unverifiable | None); None when the
    #: matches were not verified, so the map need not say so of every arc
    top1_status: npt.NDArray[np.object_] | None = None


@dataclass(frozen=True)
class Plots:
    """What the page plots beyond the numbers: the pooled histogram (None without pairs) and
    the maps of the pairs :func:`plotted_pairs` picks, by pair index."""

    pooled: Histogram | None = None
    pairs: dict[int, PairPlot] = field(default_factory=dict)


@dataclass(frozen=True)
class Report:
    """One model's report: every number of report.json, and the plots' data."""

    provenance: Provenance
    radius_m: float
    protocol: EvalProtocol
    index: str
    matches: str
    search: JsonObject | None
    pairs: list[Pair]
    sessions: list[Session]
    total: Total
    ar1_matrix: AR1Matrix
    plots: Plots = field(default_factory=Plots, metadata=PLOTS_ONLY)

    def to_json(self) -> JsonObject:
        """report.json's content, its layout in words last."""
        tree = cast(JsonObject, json_tree(self))
        return {**tree, "fields": cast(JsonObject, REPORT_FIELDS)}

    def json_text(self) -> str:
        return json.dumps(self.to_json(), indent=1)

    def with_yaw_studies(self, studies: Mapping[int, YawStudy]) -> Report:
        """This report with the yaw study of each pair in ``studies`` (by pair index)."""
        pairs = [replace(p, rotation=studies[i]) if i in studies else p
                 for i, p in enumerate(self.pairs)]  # fmt: skip
        return replace(self, pairs=pairs)

    def summary(self) -> JsonObject:
        """The headline numbers, for ``--json``."""
        pr = self.total.pr
        return {"pairs": len(self.pairs), "ar1": self.total.ar1, "f1_max": pr.f1_max,
                "auc": pr.auc}  # fmt: skip


def json_tree(value: object) -> JsonValue:
    """``value`` as :func:`dataclasses.asdict` gives it, honouring :data:`PLOTS_ONLY` and
    :data:`WHEN_SET`."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out: JsonObject = {}
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            shown = f.metadata.get("json")
            if shown == "never" or (shown == "when set" and v is None):
                continue
            out[f.name] = json_tree(v)
        return out
    if isinstance(value, list | tuple):
        return [json_tree(v) for v in value]
    if isinstance(value, dict):
        return {k: json_tree(v) for k, v in value.items()}
    return cast(JsonValue, value)


def plotted_pairs(pairs: Sequence[Pair]) -> list[int]:
    """Which pairs get maps and histograms: all of a few, else the worst and the best."""
    if len(pairs) <= 2 * PLOTTED:
        return list(range(len(pairs)))
    ranked = sorted((i for i, p in enumerate(pairs) if p.ar1 is not None),
                    key=lambda i: (pairs[i].ar1, i))  # fmt: skip
    return sorted(set(ranked[:PLOTTED]) | set(ranked[-PLOTTED:]))

"""Reports made by hand, of the types build_report gives, for tests of the renderers."""

from __future__ import annotations

from collections.abc import Sequence

from cvtstream.evaluation.types import (
    PR,
    AR1Matrix,
    ModelProvenance,
    Pair,
    Plots,
    Provenance,
    RecallAtOnePercent,
    Report,
    Total,
    Verification,
    YawStudy,
)


def provenance() -> Provenance:
    """A handcrafted model's provenance (no weights, nothing random)."""
    model = ModelProvenance(
        name="hand-made", weights="none (handcrafted)", weights_sha256=None, weights_path=None,
        random_init=None, random_seed=None, projection="not recorded", projection_config=None,
        backend="numpy", precision=None, descriptors_by=None,
    )  # fmt: skip
    return Provenance(cvtstream_version="0", command="cvtstream report",
                      created_utc="2026-01-01T00:00:00Z", index="/idx", matches="/m",
                      model=model)  # fmt: skip


def pair(
    query: str, db: str, at_n: Sequence[float | None], pr: PR, *, queries: int = 150,
    verification: Verification | None = None, rotation: YawStudy | None = None,
) -> Pair:  # fmt: skip
    """A cross pair whose queries all have a true match, with Recall@N ``at_n`` (25 values)."""
    return Pair(
        query=query, db=db, mode="cross", databases=1, search={"k": 25, "method": "exact"},
        queries=queries, searched=queries, with_true_match=queries, recall_at_n=list(at_n),
        ar1=at_n[0], ar5=at_n[4], ar20=at_n[19], recall_at_1pct=RecallAtOnePercent(at_n[2], 3),
        pr=pr, verification=verification, rotation=rotation,
    )  # fmt: skip


def report(
    pairs: list[Pair],
    total_pr: PR,
    *,
    radius: float = 10.0,
    verification: Verification | None = None,
    plots: Plots | None = None,
) -> Report:
    """The report of ``pairs``, every one a query against one database: the total pools their
    queries with the first pair's Recall@N, and the AR@1 matrix is a column."""
    at_n = pairs[0].recall_at_n
    queries = sum(p.queries for p in pairs)
    total = Total(pairs=len(pairs), queries=queries, with_true_match=queries, recall_at_n=at_n,
                  ar1=at_n[0], ar5=at_n[4], ar20=at_n[19], mean_ar1_over_pairs=at_n[0],
                  pr=total_pr, verification=verification)  # fmt: skip
    dbs = sorted({p.db for p in pairs})
    matrix = AR1Matrix(
        query=[p.query for p in pairs],
        db=dbs,
        values=[[p.ar1 if p.db == d else None for d in dbs] for p in pairs],
    )
    return Report(provenance=provenance(), radius_m=radius, protocol="nclt", index="/idx",
                  matches="/m", search={"k": 25, "method": "exact"}, pairs=pairs, sessions=[],
                  total=total, ar1_matrix=matrix, plots=plots or Plots())  # fmt: skip

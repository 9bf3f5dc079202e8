"""The one direction convention: a pair is its query session against its database, read
query → database, as the field's evaluations (CVTNet, OverlapTransformer, LoGG3D-Net) name it.

Every output names pairs through here (report.md, report.html, report.json's key order, the
terminal, Foxglove), and tables and matrices put the query first: rows are queries.
"""

from __future__ import annotations

__all__ = ["PAIR_HEAD", "pair_label"]

PAIR_HEAD = "| query | database |"  # a markdown table's columns that name a pair


def pair_label(query: str, db: str) -> str:
    """A pair's name in titles, legends, alt texts, terminal lines and Foxglove entities."""
    return f"{query} → {db}"

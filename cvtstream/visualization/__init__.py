"""Visualization: what the index and its matches look like, for a person to judge them.

Top of the data flow: it reads the index (:mod:`cvtstream.store`), the matches
(:mod:`cvtstream.retrieval`) and scans back out of their logs (:mod:`cvtstream.sources`), and
nothing below imports it. Retrieval numbers say how many matches are right; a view shows
where the wrong ones are, so a user sees which stretch of road fools the descriptor.
"""

from cvtstream.visualization.foxglove import (
    CLASS_COLORS,
    CLOUDS,
    FRAME,
    MATCHES,
    TRAJECTORIES,
    ViewSummary,
    match_class,
    write_view,
)

__all__ = [
    "CLASS_COLORS",
    "CLOUDS",
    "FRAME",
    "MATCHES",
    "TRAJECTORIES",
    "ViewSummary",
    "match_class",
    "write_view",
]

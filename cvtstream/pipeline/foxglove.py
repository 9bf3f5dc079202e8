"""The Foxglove job: one MCAP showing an index's trajectories and its matches.

What ``cvtstream foxglove`` runs (:func:`cvtstream.visualization.write_view`), with its settings
validated first.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field

from cvtstream.config import Settings
from cvtstream.visualization.foxglove import ViewSummary

__all__ = ["FoxgloveStage", "run_foxglove"]


class FoxgloveStage(Settings):
    """Which index and matches to show, where, and whether with the matched scans' clouds."""

    what: ClassVar[str] = "foxglove stage"

    index: Path
    matches: Path
    out: Path = Field(description="the MCAP file to write")
    clouds: bool = Field(default=False, description="add the matched scans' point clouds")
    max_clouds: int = Field(default=200, ge=0)
    sessions: list[str] | None = Field(default=None, description="names or globs")
    logs: Path | None = Field(
        default=None, description="the folder that holds the logs now, if they moved (clouds)"
    )


def run_foxglove(stage: FoxgloveStage) -> ViewSummary:
    from cvtstream.visualization import write_view

    return write_view(stage.index, stage.matches, stage.out, clouds=stage.clouds,
                      max_clouds=stage.max_clouds, sessions=stage.sessions,
                      logs=stage.logs)  # fmt: skip

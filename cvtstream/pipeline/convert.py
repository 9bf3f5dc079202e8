"""The convert job: a KITTI, NCLT or PCD folder as a ROS 2 MCAP session log, or a rosbag2 /
ROS 1 bag copied into an MCAP log message for message."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, model_validator

from cvtstream.choices import Axes, DatasetKind
from cvtstream.config import Settings
from cvtstream.sources.datasets import ConvertResult

__all__ = ["ConvertStage", "run_convert"]


class ConvertStage(Settings):
    """Which folder, in which layout, with which pose, calibration and time files."""

    what: ClassVar[str] = "convert stage"

    kind: DatasetKind
    src: Path
    out: Path = Field(description="the session log to write (.mcap)")
    poses: Path | None = Field(default=None, description="KITTI, NCLT, TUM or CSV pose file")
    calib: Path | None = Field(default=None, description="KITTI calib.txt (Tr: velo->cam)")
    times: Path | None = Field(default=None, description="KITTI times.txt")
    start_ns: int | None = Field(default=None, description="time of the first scan (KITTI, PCD)")
    axes: Axes = "flu"

    @model_validator(mode="after")
    def _only_what_the_layout_reads(self) -> ConvertStage:
        if self.kind == "rosbag":
            given = [k for k in ("poses", "calib", "times", "start_ns") if getattr(self, k)]
            if given:
                raise ValueError(
                    f"{', '.join(given)}: a bag is copied as it is, with its own poses and times"
                )
            return self
        if self.kind != "kitti" and (self.calib is not None or self.times is not None):
            raise ValueError("calib and times are KITTI's files")
        if self.kind == "nclt" and self.start_ns is not None:
            raise ValueError("start_ns: NCLT's times are in its file names")
        return self

    def options(self) -> dict[str, Any]:
        """The importer's own options, and only those the layout takes."""
        options: dict[str, Any] = {} if self.start_ns is None else {"start_ns": self.start_ns}
        if self.kind == "kitti":
            options.update(calib=self.calib, times=self.times)
        elif self.kind == "nclt":
            options.update(axes=self.axes)
        return options


def run_convert(stage: ConvertStage) -> ConvertResult:
    if stage.kind == "rosbag":
        from cvtstream.sources.bag_convert import convert_bag

        return convert_bag(stage.src, stage.out)
    from cvtstream.sources.datasets import convert

    return convert(stage.kind, stage.src, stage.out, poses=stage.poses, **stage.options())

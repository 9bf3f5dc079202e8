"""Dataset importers: turn public dataset folders (KITTI, NCLT, PCD) into ROS 2 MCAP sessions.

Everything downstream reads MCAP only; converting once, with the poses attached as a recorder
would have logged them, keeps dataset quirks (file layouts, camera-frame ground truth, odd axes)
out of the pipeline. Each format is one module with ``iter_frames(src, ...)``; :func:`convert`
streams its frames into a :class:`SessionWriter`.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cvtstream.errors import ConfigError, SourceError
from cvtstream.sources.datasets import kitti, nclt, pcd
from cvtstream.sources.datasets._common import Frame, SkipHandler
from cvtstream.sources.session_writer import SessionWriter

__all__ = ["IMPORTERS", "WRITER_OPTIONS", "ConvertResult", "Frame", "Importer", "convert"]


@dataclass(frozen=True)
class Importer:
    """One dataset format: how to read its frames and where a recorder would have put them."""

    name: str
    iter_frames: Callable[..., Iterator[Frame]]
    lidar_topic: str
    frame_id: str
    summary: str

    @property
    def options(self) -> tuple[str, ...]:
        """Keyword options ``iter_frames`` takes besides ``poses`` and ``on_skip``."""
        params = inspect.signature(self.iter_frames).parameters.values()
        return tuple(
            p.name
            for p in params
            if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name not in ("poses", "on_skip")
        )


IMPORTERS: dict[str, Importer] = {
    "kitti": Importer(
        "kitti",
        kitti.iter_frames,
        kitti.LIDAR_TOPIC,
        kitti.FRAME_ID,
        "KITTI odometry: NNNNNN.bin scans, camera-frame ground truth",
    ),
    "nclt": Importer(
        "nclt",
        nclt.iter_frames,
        nclt.LIDAR_TOPIC,
        nclt.FRAME_ID,
        "NCLT: velodyne_sync/<utime>.bin scans, groundtruth_<date>.csv",
    ),
    "pcd": Importer(
        "pcd",
        pcd.iter_frames,
        pcd.LIDAR_TOPIC,
        pcd.FRAME_ID,
        "folder of .pcd files (ascii or binary), times from names or a fixed rate",
    ),
}
"""Format name (as the CLI spells it) -> importer."""

WRITER_OPTIONS = (
    "lidar_topic",
    "frame_id",
    "world_frame",
    "pose_topic",
    "chunk_size",
    "compression",
)
"""Options :func:`convert` passes to :class:`SessionWriter` instead of the importer."""


@dataclass(frozen=True)
class ConvertResult:
    """What a conversion wrote, so the CLI can report it and tests can check it."""

    out: Path
    scans: int
    with_pose: int
    without_pose: int
    skipped: int = 0
    #: Messages copied, for a bag rewritten as MCAP (None for a dataset folder).
    messages: int | None = None
    #: What was wrong in a bag copied up to its damage.
    damage: list[str] = field(default_factory=list)


def convert(
    kind: str,
    src: str | Path,
    out: str | Path,
    *,
    poses: str | Path | None = None,
    **options: Any,
) -> ConvertResult:
    """Convert dataset folder ``src`` of format ``kind`` into the session log ``out``.

    ``options`` go to the importer's ``iter_frames`` (e.g. ``calib``, ``axes``, ``rate``) or, for
    :data:`WRITER_OPTIONS`, to the writer; topic and frame default to the format's usual names.
    Bad scan files are skipped and counted; an unusable folder or pose file raises and leaves no
    output file (nor does a conversion that finds no readable scan at all).
    """
    importer = IMPORTERS.get(kind)
    if importer is None:
        raise ConfigError(f"unknown dataset kind {kind!r}; known: {', '.join(sorted(IMPORTERS))}")
    writer_opts: dict[str, Any] = {
        "lidar_topic": importer.lidar_topic,
        "frame_id": importer.frame_id,
    }
    reader_opts: dict[str, Any] = {}
    allowed = importer.options
    for key, value in options.items():
        if key in WRITER_OPTIONS:
            if value is not None:
                writer_opts[key] = value
        elif key in allowed:
            reader_opts[key] = value
        else:
            raise ConfigError(
                f"{kind} importer has no option {key!r}; options: "
                f"{', '.join(sorted(allowed + WRITER_OPTIONS))}"
            )
    skipped = 0

    def count_skip(_err: SourceError) -> None:
        nonlocal skipped
        skipped += 1

    on_skip: SkipHandler = count_skip
    frames = importer.iter_frames(src, poses=poses, on_skip=on_skip, **reader_opts)
    out_path = Path(out)
    with_pose = without_pose = 0
    with SessionWriter(out_path, **writer_opts) as writer:
        for frame in frames:
            writer.write_scan(frame.stamp_ns, frame.points, frame.pose)
            if frame.pose is None:
                without_pose += 1
            else:
                with_pose += 1
        if writer.scans_written == 0:
            raise SourceError(src, f"no readable scans ({skipped} skipped)")
    return ConvertResult(out_path, with_pose + without_pose, with_pose, without_pose, skipped)

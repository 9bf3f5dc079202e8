"""Training data: every scan's projection, cached once in a float16 file read by memory map.

Reading a scan out of a log is the costly part, and training visits each scan many times, so
the projections are written once, streaming, to ``<cache>.f16`` (10 x 32 x 900 float16 per
scan, 576 KB) with positions and times beside them in ``<cache>.json``; training then reads
the tuples it needs from the memory map, so memory stays bounded however long the sessions
are. Augmented training projects anew at every visit (1.6 ms a scan), so with ``points`` the
points are cached too, in ``<cache>.xyz`` (float32 x, y, z; 360 KB a VLP-16 scan).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.atomic import AtomicFile, write_text_atomic
from cvtstream.errors import ConfigError
from cvtstream.projection.config import ProjectionConfig
from cvtstream.projection.riv_bev import project_batch
from cvtstream.sources.scans import read_scans

__all__ = ["ScanCache", "build_cache"]


@dataclass
class ScanCache:
    """Projections [N, C, H, W] float16 (memory-mapped), sensor positions, sessions, stamps."""

    images: np.memmap
    position: npt.NDArray[np.float64]
    session: npt.NDArray[np.str_]
    stamp_ns: npt.NDArray[np.int64]
    xyz: npt.NDArray[np.float32] | None = None  # every scan's points (memory-mapped)
    offsets: npt.NDArray[np.int64] | None = None  # scan i is xyz[offsets[i]:offsets[i + 1]]

    def __len__(self) -> int:
        return int(self.position.shape[0])

    def batch(self, rows: Sequence[int]) -> npt.NDArray[np.float32]:
        return np.asarray(self.images[np.asarray(rows)], dtype=np.float32)

    def points(self, row: int) -> npt.NDArray[np.float32]:
        """Scan ``row``'s points [N, 3] (a cache built with ``points=True``)."""
        if self.xyz is None or self.offsets is None:
            raise ConfigError("this training cache holds no points: build it with points=True")
        return np.asarray(self.xyz[self.offsets[row] : self.offsets[row + 1]])


def build_cache(
    sources: Sequence[str | Path],
    path: str | Path,
    config: ProjectionConfig,
    batch: int = 16,
    *,
    points: bool = False,
) -> ScanCache:
    """Project every scan with a pose of ``sources`` into ``path`` (reused when it matches);
    ``points``: keep the points as well, for augmentation."""
    base = Path(path)
    meta_path = base.with_name(base.name + ".json")
    data_path = base.with_name(base.name + ".f16")
    xyz_path = base.with_name(base.name + ".xyz")
    key = {"sources": [str(Path(s).resolve()) for s in sources], "projection": config.model_dump()}
    key = json.loads(json.dumps(key | ({"points": True} if points else {})))
    if meta_path.exists() and data_path.exists() and (xyz_path.exists() or not points):
        meta = json.loads(meta_path.read_text())
        if meta.get("key") == key:
            return _open(meta, base, config)
    positions, sessions, stamps = [], [], []
    offsets = [0]
    unposed: dict[str, int] = {}  # session -> scans without a pose
    out = AtomicFile(data_path)
    xyz_out = AtomicFile(xyz_path) if points else None
    try:
        pending: list[np.ndarray] = []

        def flush() -> None:
            out.file.write(project_batch(pending, config).astype(np.float16).tobytes())
            pending.clear()

        for scan in read_scans(sources):
            if scan.pose is None:
                unposed[scan.session] = unposed.get(scan.session, 0) + 1
                continue  # no pose, no label
            pending.append(scan.points)
            if xyz_out is not None:
                xyz_out.file.write(np.ascontiguousarray(scan.points[:, :3], np.float32).tobytes())
                offsets.append(offsets[-1] + scan.num_points)
            positions.append(scan.pose[:3, 3])
            sessions.append(scan.session)
            stamps.append(scan.stamp_ns)
            if len(pending) == batch:
                flush()
        if pending:
            flush()
        blind = sorted(set(unposed) - set(sessions))
        if blind:
            raise ConfigError(
                "training sessions without poses: "
                + ", ".join(f"{s} ({unposed[s]} scans, none posed)" for s in blind)
                + "; labels come from the poses: give the logs a pose source or leave them out"
            )
        out.commit()
        if xyz_out is not None:
            xyz_out.commit()
    except BaseException:
        out.abort()
        if xyz_out is not None:
            xyz_out.abort()
        raise
    if not positions:
        raise ConfigError("no scans with a pose in the training sessions: nothing to learn from")
    meta = {
        "key": key,
        "count": len(positions),
        "position": np.asarray(positions).tolist(),
        "session": sessions,
        "stamp_ns": stamps,
    }
    if points:
        meta["offsets"] = offsets
    write_text_atomic(meta_path, json.dumps(meta))
    return _open(meta, base, config)


def _open(meta: dict[str, Any], base: Path, config: ProjectionConfig) -> ScanCache:
    count = int(meta["count"])
    data_path = base.with_name(base.name + ".f16")
    images = np.memmap(data_path, dtype=np.float16, mode="r", shape=(count, *config.shape))
    xyz: npt.NDArray[np.float32] | None = None
    offsets = None
    if "offsets" in meta:
        offsets = np.asarray(meta["offsets"], dtype=np.int64)
        total = int(offsets[-1])
        xyz = (
            np.memmap(base.with_name(base.name + ".xyz"), np.float32, "r", shape=(total, 3))
            if total
            else np.zeros((0, 3), np.float32)
        )
    return ScanCache(
        images=images,
        position=np.asarray(meta["position"], dtype=np.float64).reshape(count, 3),
        session=np.asarray(meta["session"]),
        stamp_ns=np.asarray(meta["stamp_ns"], dtype=np.int64),
        xyz=xyz,
        offsets=offsets,
    )

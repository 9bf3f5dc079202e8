"""The trajectory export job: each session's poses as TUM or KITTI files, for evo and the like.

What ``cvtstream poses`` runs. Three sources, one at a time: an index (the poses its scans were
indexed with: ground truth or odometry, whichever pose source indexing used), the logs
themselves (any pose source, looked up at every scan's stamp, so that two exports of the same
logs, say the ground truth and the odometry, hold the same stamps line for line and
``evo_ape`` compares them as they are), or a g2o file ``cvtstream posegraph`` wrote (the graph
as built or its optimised values), mapped back to the scans by its vertex map.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt
from pydantic import Field, model_validator

from cvtstream.choices import TrajectoryFormat
from cvtstream.config import Settings
from cvtstream.errors import ConfigError, SourceError

__all__ = ["PosesResult", "PosesStage", "export_poses"]

_SUFFIX = {"tum": ".tum", "kitti": ".kitti"}


class PosesStage(Settings):
    """Where the poses come from (exactly one of ``index``, ``logs``, ``graph``), which
    sessions, and the files' format."""

    what: ClassVar[str] = "poses stage"

    out: Path = Field(description="the folder for SESSION.tum or SESSION.kitti")
    format: TrajectoryFormat = "tum"
    index: Path | None = Field(default=None, description="an index folder: its scans' poses")
    logs: list[str] | None = Field(default=None, description="logs: files, folders or globs")
    poses: str = Field(default="auto", description="--logs: the pose source, as index takes it")
    graph: Path | None = Field(default=None, description="a g2o file cvtstream posegraph wrote")
    vertex_map: Path | None = Field(
        default=None, description="--graph: its vertex map (default: the one posegraph wrote)"
    )
    sessions: list[str] | None = Field(default=None, description="names or globs")

    @model_validator(mode="after")
    def _one_source(self) -> PosesStage:
        given = [n for n in ("index", "logs", "graph") if getattr(self, n)]
        if len(given) != 1:
            raise ValueError(
                "give the poses' source: one of an index (--index), logs (LOGS...) or a pose "
                f"graph (--graph){'; got ' + ' and '.join(given) if given else ''}"
            )
        return self

    def map_of_graph(self) -> Path:
        """``graph-optimized.g2o`` and ``graph.g2o`` -> ``graph-vertices.csv``."""
        assert self.graph is not None
        stem = self.graph.stem.removesuffix("-optimized")
        return self.vertex_map or self.graph.with_name(f"{stem}-vertices.csv")


@dataclass(frozen=True)
class PosesResult:
    """The files written, one per session, and what was left out."""

    stage: PosesStage
    files: dict[str, Path]
    poses: dict[str, int]
    skipped: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """What ``poses --json`` ends with."""
        return {"out": str(self.stage.out), "format": self.stage.format,
                "files": {s: str(p) for s, p in self.files.items()}, "poses": self.poses,
                "skipped": self.skipped, "problems": self.problems}  # fmt: skip


Stamped = tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]


def _from_index(stage: PosesStage) -> Iterator[tuple[str, Stamped]]:
    from cvtstream.posegraph.graph import read_trajectories

    assert stage.index is not None
    for name, trajectory in read_trajectories(stage.index, stage.sessions).items():
        yield name, (trajectory.stamp_ns, trajectory.poses)


def _from_graph(stage: PosesStage) -> Iterator[tuple[str, Stamped]]:
    from cvtstream.posegraph.g2o import VERTEX_MAP_COLUMNS, read_g2o_vertices
    from cvtstream.retrieval.matching import select

    assert stage.graph is not None
    vertices = read_g2o_vertices(stage.graph)
    where = stage.map_of_graph()
    rows: dict[str, list[tuple[int, int]]] = {}
    try:
        with open(where, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != VERTEX_MAP_COLUMNS:
                raise SourceError(where, f"not a vertex map (columns {reader.fieldnames})")
            for row in reader:
                rows.setdefault(row["session"], []).append(
                    (int(row["vertex"]), int(row["stamp_ns"]))
                )
    except OSError as exc:
        raise SourceError(where, f"cannot read the graph's vertex map: {exc.strerror}") from exc
    except ValueError as exc:
        raise SourceError(where, f"not a vertex map: {exc}") from exc
    names = list(rows) if stage.sessions is None else select(list(rows), stage.sessions, str(where))
    for name in names:
        ids = [v for v, _ in rows[name]]
        missing = [v for v in ids if v not in vertices]
        if missing:
            raise SourceError(stage.graph, f"vertex {missing[0]} of {where.name} is not in it")
        stamps = np.array([t for _, t in rows[name]], dtype=np.int64)
        yield name, (stamps, np.array([vertices[v] for v in ids]).reshape(-1, 4, 4))


def _from_logs(
    stage: PosesStage, skipped: dict[str, int], problems: list[str]
) -> Iterator[tuple[str, Stamped]]:
    from fnmatch import fnmatchcase

    from cvtstream.sources.scans import ScanReader

    assert stage.logs is not None
    reader = ScanReader(stage.logs, poses=stage.poses, quiet=True)
    stamps: dict[str, list[int]] = {}
    poses: dict[str, list[npt.NDArray[np.float64]]] = {}
    for scan in reader:  # only the poses are kept: 128 bytes a scan
        if stage.sessions and not any(fnmatchcase(scan.session, p) for p in stage.sessions):
            continue
        if scan.pose is None:
            skipped["scan without a pose"] = skipped.get("scan without a pose", 0) + 1
            continue
        stamps.setdefault(scan.session, []).append(scan.stamp_ns)
        poses.setdefault(scan.session, []).append(scan.pose)
    problems.extend([*reader.report.failed, *(str(d) for d in reader.report.damage)])
    for name in stamps:
        order = np.argsort(np.array(stamps[name], dtype=np.int64), kind="stable")
        yield name, (np.array(stamps[name], dtype=np.int64)[order], np.array(poses[name])[order])


def export_poses(stage: PosesStage) -> PosesResult:
    """Write one pose file per session in ``stage.out``, each whole or not at all."""
    from cvtstream.sources.pose_files import write_pose_file

    skipped: dict[str, int] = {}
    problems: list[str] = []
    if stage.index is not None:
        sessions = _from_index(stage)
    elif stage.graph is not None:
        sessions = _from_graph(stage)
    else:
        sessions = _from_logs(stage, skipped, problems)
    files: dict[str, Path] = {}
    counts: dict[str, int] = {}
    for name, (stamps, poses) in sessions:
        path = stage.out / f"{name}{_SUFFIX[stage.format]}"
        files[name] = write_pose_file(path, stamps, poses, format=stage.format)
        counts[name] = len(stamps)
    if not files:
        raise ConfigError(f"no posed scan to export{': ' + problems[0] if problems else ''}")
    return PosesResult(stage, files, counts, skipped, problems)

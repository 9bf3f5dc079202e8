"""The pose-graph tests' scenario: ground-truth drives, drifting odometry, and the index and
matches folders made from them, as real part files."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from cvtstream.geometry import matrix_to_quat
from cvtstream.posegraph import SessionTrajectory
from cvtstream.retrieval.matches import write_part
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.parquet import PartWriter
from cvtstream.store.schema import table_schema

F64 = npt.NDArray[np.float64]
_EPOCH = 1_772_438_400 * 10**9
_HEIGHT = 1.7


def _planar(x: F64, y: F64, yaw: F64) -> F64:
    """[N, 4, 4] sensor poses driving on the plane at the sensor's height."""
    out = np.tile(np.eye(4), (len(x), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 0, 3], out[:, 1, 3], out[:, 2, 3] = x, y, _HEIGHT
    return out


def _loop_route(n: int, laps: float, radius: float, start: F64 | None = None) -> F64:
    """Ground truth: ``laps`` times round a circle, counter-clockwise, from ``start`` (4x4)."""
    a = np.linspace(0.0, 2 * math.pi * laps, n)
    poses = _planar(radius * np.sin(a), radius * (1 - np.cos(a)), a)
    return poses if start is None else start @ poses


def _odometry(truth: F64, seed: int, scale: float = 1.01, yaw_bias: float = 6e-4) -> F64:
    """Wheel odometry of ``truth``: its steps with a scale error, a yaw-rate bias and noise,
    integrated from the identity (each session's odometry frame is its own)."""
    rng = np.random.default_rng(seed)
    steps = np.linalg.inv(truth[:-1]) @ truth[1:]
    out = [np.eye(4)]
    for step in steps:
        dx, dy = step[0, 3] * scale, step[1, 3] * scale
        dyaw = math.atan2(step[1, 0], step[0, 0]) + yaw_bias + rng.normal(0, 2e-4)
        out.append(out[-1] @ _planar(np.array([dx]), np.array([dy]), np.array([dyaw]))[0])
    odom = np.array(out)
    odom[:, 2, 3] = _HEIGHT
    return odom


@dataclass
class Session:
    name: str
    truth: F64
    odometry: F64

    @property
    def seq(self) -> npt.NDArray[np.int64]:
        return np.arange(len(self.truth), dtype=np.int64) * 2  # not ids: seq need not be dense


def scan_stamps(number: int, n: int) -> npt.NDArray[np.int64]:
    """Where the index puts session ``number``'s ``n`` scans in time (10 Hz, days apart)."""
    return (_EPOCH + number * 10**12 + np.arange(n, dtype=np.int64) * 100_000_000).astype(np.int64)


def _fixed_lists(values: npt.NDArray[np.generic], size: int) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), size)


def _write_index(
    root: Path, sessions: Sequence[Session], *, truth: bool = False, logs: Path | None = None
) -> Path:
    """An index of the sessions (odometry poses, or the ground truth), real part files; a
    pose that is NaN is written as nulls, as the index writes a scan without a pose. The
    logs it names are ``logs/SESSION.mcap`` (``/logs`` by default, which does not exist)."""
    schema = table_schema("descriptors", dim=4, signature=8)
    for number, s in enumerate(sessions):
        poses = s.truth if truth else s.odometry
        n = len(poses)
        posed = np.isfinite(poses).all(axis=(1, 2))
        q = np.full((n, 4), np.nan)
        q[posed] = np.array([matrix_to_quat(p)[0] for p in poses[posed]]).reshape(-1, 4)
        fields = np.concatenate([poses[:, :3, 3], q], axis=1)
        stamps = scan_stamps(number, n)
        columns = {
            "session": [s.name] * n,
            "log": [str((logs or Path("/logs")) / f"{s.name}.mcap")] * n,
            "topic": ["/points"] * n,
            "seq": s.seq,
            "stamp_ns": stamps + 7,
            "log_time_ns": stamps + 10**8,
            "frame_id": ["velodyne"] * n,
            "num_points": np.full(n, 1000, np.int32),
            "descriptor": _fixed_lists(np.zeros(4 * n, np.float32), 4),
            "yaw_signature": _fixed_lists(np.zeros(8 * n, np.uint8), 8),
        }
        for i, name in enumerate(["x", "y", "z", "qx", "qy", "qz", "qw"]):
            columns[name] = pa.array(fields[:, i], from_pandas=True)  # NaN: null
        table = pa.table({f.name: columns[f.name] for f in schema}, schema=schema)
        with PartWriter(IndexDir(root).part_path(s.name, "u0"), schema, {"test": True}) as w:
            w.write(table)
    return root


@dataclass(frozen=True)
class Match:
    """One matches row: db scan ``db_row`` of ``db``, query scan ``q_row`` of ``query``."""

    query: Session
    q_row: int
    db: Session
    db_row: int
    relative: F64 | None = None  # T_db_query; the ground truth's when None
    status: str | None = "verified"
    fitness: float | None = 0.1


def _write_matches(out: Path, matches: Sequence[Match]) -> Path:
    """Matches v2 parts, one per query session, every column of the schema."""
    schema = table_schema("matches")
    by_query: dict[str, list[Match]] = {}
    for m in matches:
        by_query.setdefault(m.query.name, []).append(m)
    for query, rows in by_query.items():
        cols: dict[str, list[object]] = {f.name: [] for f in schema}
        for rank, m in enumerate(rows):
            truth = np.linalg.inv(m.db.truth[m.db_row]) @ m.query.truth[m.q_row]
            rel = truth if m.relative is None else m.relative
            q, t = matrix_to_quat(rel)
            verified = None if m.status in (None, "unverifiable") else m.status == "verified"
            posed = m.status is not None
            row = {
                "query_session": query, "query_seq": int(m.query.seq[m.q_row]),
                "query_stamp_ns": 0, "db_session": m.db.name,
                "db_seq": int(m.db.seq[m.db_row]), "db_stamp_ns": 0, "rank": rank,
                "distance": 0.1, "yaw_deg": None, "geo_distance_m": None, "is_true": None,
                "verify_status": m.status, "verify_reason": None, "verified": verified,
                "converged": posed, "iterations": 5 if posed else None,
                "fitness": m.fitness if posed else None, "inlier_ratio": 0.9 if posed else None,
                "rel_x": t[0] if posed else None, "rel_y": t[1] if posed else None,
                "rel_z": t[2] if posed else None, "rel_qx": q[0] if posed else None,
                "rel_qy": q[1] if posed else None, "rel_qz": q[2] if posed else None,
                "rel_qw": q[3] if posed else None, "pose_error_m": None, "pose_error_deg": None,
            }  # fmt: skip
            for name, value in row.items():
                cols[name].append(value)
        write_part(out, query, pa.table(cols, schema=schema), {"mode": "test"})
    return out


def _revisits(query: Session, db: Session, *, every: int = 4, within: float = 2.0,
              gap: int = 60, rng: np.random.Generator | None = None) -> list[Match]:  # fmt: skip
    """Exact loops (ground truth relative poses, a little noise) between scans that the ground
    truth puts within ``within`` m of each other (at least ``gap`` scans apart in a session)."""
    rng = rng or np.random.default_rng(0)
    out = []
    for i in range(0, len(query.truth), every):
        d = np.linalg.norm(db.truth[:, :2, 3] - query.truth[i, :2, 3], axis=1)
        if query is db:
            d[max(0, i - gap) :] = np.inf  # its own past only
        j = int(np.argmin(d))
        if d[j] < within:
            rel = np.linalg.inv(db.truth[j]) @ query.truth[i]
            rel[:2, 3] += rng.normal(0.0, 0.02, 2)
            out.append(Match(query, i, db, j, relative=rel, fitness=float(rng.uniform(0.05, 0.2))))
    return out


def _truths(sessions: Sequence[Session]) -> dict[str, SessionTrajectory]:
    return {
        s.name: SessionTrajectory(s.name, s.seq, np.zeros(len(s.seq), np.int64), s.truth)
        for s in sessions
    }

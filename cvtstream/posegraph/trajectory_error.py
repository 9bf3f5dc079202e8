"""Absolute trajectory error (ATE): how far the sensor positions are from the ground truth.

Why two numbers: aligned one session at a time, ATE says how straight each drive's own
trajectory is (drift); aligned jointly, with one transform for every session, it also says
whether the sessions agree with each other, i.e. whether the merged map is one map.

Alignment is rigid (rotation and translation, no scale: Kabsch/Umeyama without the scale
term), least squares over the positions; scans are paired by ``(session, seq)``. RMSE in m.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.errors import InvalidArgumentError
from cvtstream.posegraph.graph import SessionTrajectory

__all__ = ["TrajectoryError", "ate_rmse", "rigid_alignment", "trajectory_error"]

F64 = npt.NDArray[np.float64]


def rigid_alignment(source: npt.ArrayLike, target: npt.ArrayLike) -> F64:
    """The 4x4 rigid transform T minimising sum |T @ source_i - target_i|^2 ([N, 3] each).

    Fewer than three points, or collinear ones, leave rotations that fit equally well; the SVD
    then picks one of them (still a proper rotation, det +1).
    """
    a = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    if a.shape != b.shape or not len(a):
        raise InvalidArgumentError(f"alignment needs paired points, got {a.shape} and {b.shape}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)) or 1.0)])
    out = np.eye(4)
    out[:3, :3] = u @ d @ vt
    out[:3, 3] = cb - out[:3, :3] @ ca
    return out


def _squared_errors(estimate: F64, truth: F64) -> F64:
    t = rigid_alignment(estimate, truth)
    moved = estimate @ t[:3, :3].T + t[:3, 3]
    out: F64 = np.sum(np.square(moved - truth), axis=1)
    return out


def ate_rmse(estimate: npt.ArrayLike, truth: npt.ArrayLike) -> float:
    """RMSE (m) of positions ``estimate`` against ``truth`` ([N, 3]) after rigid alignment."""
    e = np.asarray(estimate, dtype=np.float64).reshape(-1, 3)
    return math.sqrt(float(_squared_errors(e, np.asarray(truth, np.float64).reshape(-1, 3)).mean()))


@dataclass(frozen=True)
class TrajectoryError:
    """ATE of a set of sessions: ``per_session`` (each aligned on its own), ``separate`` (all
    scans pooled, each session still aligned on its own), ``joint`` (one alignment for all),
    all RMSE in m; ``scans`` the number of scans paired per session."""

    per_session: dict[str, float]
    separate: float
    joint: float
    scans: dict[str, int]


def _paired(estimate: SessionTrajectory, truth: SessionTrajectory) -> tuple[F64, F64]:
    _, ie, it = np.intersect1d(estimate.seq, truth.seq, return_indices=True)
    return estimate.positions[ie], truth.positions[it]


def trajectory_error(
    estimate: Mapping[str, SessionTrajectory], truth: Mapping[str, SessionTrajectory]
) -> TrajectoryError:
    """ATE of ``estimate`` against ``truth`` over the sessions and scans both hold."""
    pairs = {name: _paired(estimate[name], truth[name]) for name in estimate if name in truth}
    pairs = {name: p for name, p in pairs.items() if len(p[0])}
    if not pairs:
        raise InvalidArgumentError("no scan is in both the estimate and the ground truth")
    squared = {name: _squared_errors(e, t) for name, (e, t) in pairs.items()}
    pooled = np.concatenate(list(squared.values()))
    all_e = np.concatenate([e for e, _ in pairs.values()])
    all_t = np.concatenate([t for _, t in pairs.values()])
    return TrajectoryError(
        per_session={name: math.sqrt(float(s.mean())) for name, s in squared.items()},
        separate=math.sqrt(float(pooled.mean())),
        joint=ate_rmse(all_e, all_t),
        scans={name: len(e) for name, (e, _) in pairs.items()},
    )

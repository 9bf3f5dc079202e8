"""How the vehicle moves: a smooth path, a speed profile a driver would drive, and odometry.

* :class:`Path`: straight lines joined by circular arcs, evaluated exactly at any arc length.
* :class:`Drive`: the path in time. Speed is capped by a cruise speed and by lateral
  acceleration in bends, limited in acceleration and braking, and drops to zero at the stops
  (stop lines, with a dwell); the timing comes from integrating it.
* :func:`wheel_odometry`: what the vehicle's own odometry reports: speed and yaw rate with a
  scale error, a yaw-rate bias and noise, integrated, so it drifts the way real odometry does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cvtstream.errors import InvalidArgumentError

__all__ = ["Drive", "Motion", "Odometry", "Path", "differences", "wheel_odometry"]

F64 = npt.NDArray[np.float64]


def differences(
    arc_at: Callable[[F64], F64], t: npt.ArrayLike, h: float, duration: float
) -> tuple[F64, F64, F64]:
    """Speed, acceleration and arc length at ``t`` by central differences over ``h`` seconds,
    the window kept inside the drive: a log starts mid-drive, so before 0 there is no motion
    to difference against (clamping there read a standing start: 30 m/s^2 at cruise)."""
    t = np.asarray(t, dtype=np.float64)
    lo = np.clip(t - h, 0.0, max(duration - 2.0 * h, 0.0))
    hi = lo + 2.0 * h
    s0, s1, s2 = arc_at(lo), arc_at(lo + h), arc_at(hi)
    return (s2 - s0) / (2.0 * h), (s2 - 2.0 * s1 + s0) / (h * h), arc_at(t)


class Motion(Protocol):
    """How a session moves in time: a planned :class:`Drive`, or a real route's
    (:class:`~cvtstream.synth.route.RouteDrive`)."""

    @property
    def duration(self) -> float: ...

    def arc_at(self, t: npt.ArrayLike) -> F64: ...

    def kinematics(self, t: npt.ArrayLike, h: float = 0.25) -> tuple[F64, F64, F64]: ...

    def pose(self, t: npt.ArrayLike) -> tuple[F64, F64, F64]: ...


@dataclass(frozen=True)
class Path:
    """Segments of constant curvature: start x, y, heading, length and curvature of each."""

    x0: F64
    y0: F64
    h0: F64
    length: F64
    kappa: F64

    @property
    def total(self) -> float:
        return float(self.length.sum())

    @property
    def starts(self) -> F64:
        return np.concatenate([[0.0], np.cumsum(self.length)[:-1]])

    @classmethod
    def through(cls, corners: npt.ArrayLike, radii: npt.ArrayLike) -> Path:
        """A path along the polyline ``corners`` [K, 2], each inner corner rounded off by an
        arc of its radius (``radii`` [K - 2]); a straight-through corner needs none."""
        pts = np.asarray(corners, dtype=np.float64)
        rad = np.asarray(radii, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2 or rad.shape != (max(pts.shape[0] - 2, 0),):
            raise InvalidArgumentError("a path needs K >= 2 corners and K - 2 radii")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        if (seg_len <= 0).any():
            raise InvalidArgumentError("a path's corners must be distinct")
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        turn = np.angle(np.exp(1j * np.diff(heading)))  # signed turn at each inner corner
        tangent = np.where(np.abs(turn) > 1e-9, rad * np.tan(np.abs(turn) / 2), 0.0)
        x0, y0, h0, length, kappa = [], [], [], [], []
        for k in range(seg.shape[0]):
            cut_in = tangent[k - 1] if k > 0 else 0.0
            cut_out = tangent[k] if k < len(tangent) else 0.0
            straight = seg_len[k] - cut_in - cut_out
            if straight < -1e-6:
                raise InvalidArgumentError("a bend's radius is too large for its segments")
            u = seg[k] / seg_len[k]
            start = pts[k] + u * cut_in
            x0.append(start[0])
            y0.append(start[1])
            h0.append(heading[k])
            length.append(max(straight, 0.0))
            kappa.append(0.0)
            if k < len(tangent) and tangent[k] > 0:
                end = pts[k + 1] - u * cut_out
                x0.append(end[0])
                y0.append(end[1])
                h0.append(heading[k])
                length.append(rad[k] * abs(turn[k]))
                kappa.append(math.copysign(1.0 / rad[k], turn[k]))
        return cls(*(np.asarray(v, dtype=np.float64) for v in (x0, y0, h0, length, kappa)))

    def at(self, s: npt.ArrayLike) -> tuple[F64, F64, F64, F64]:
        """x, y, heading (unwrapped) and curvature at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.total)
        k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, len(self.length) - 1)
        u = s - self.starts[k]
        h0, kap = self.h0[k], self.kappa[k]
        curved = np.abs(kap) > 0
        safe = np.where(curved, kap, 1.0)
        dx = np.where(curved, (np.sin(h0 + kap * u) - np.sin(h0)) / safe, u * np.cos(h0))
        dy = np.where(curved, (np.cos(h0) - np.cos(h0 + kap * u)) / safe, u * np.sin(h0))
        # Unwrapped heading: the total turn before each segment, plus the turn inside it.
        turned = np.concatenate([[0.0], np.cumsum(self.length * self.kappa)])
        base = self.h0[0] + turned[k]
        return self.x0[k] + dx, self.y0[k] + dy, base + kap * u, kap


@dataclass(frozen=True)
class Drive:
    """A path in time: arc length ``s`` reached at time ``t`` (seconds from the start)."""

    path: Path
    t: F64
    s: F64

    @classmethod
    def plan(
        cls,
        path: Path,
        *,
        cruise: float,
        stops: npt.ArrayLike = (),
        dwell: npt.ArrayLike = (),
        start: float = 0.0,
        lateral_accel: float = 2.0,
        accel: float = 1.5,
        brake: float = 2.5,
        step: float = 0.25,
    ) -> Drive:
        """Drive ``path`` from arc length ``start`` at up to ``cruise`` m/s, stopping at arc
        lengths ``stops`` for ``dwell`` seconds each; starts already moving (a log starts
        mid-drive)."""
        if not cruise > 0:
            raise InvalidArgumentError(f"cruise speed must be positive, got {cruise}")
        if not 0.0 <= start < path.total:
            raise InvalidArgumentError(f"start {start} is not on the path (0 .. {path.total})")
        grid = np.arange(start, path.total + step, step)
        grid[-1] = min(grid[-1], path.total)
        *_, kappa = path.at(grid)
        with np.errstate(divide="ignore"):
            v = np.minimum(cruise, np.sqrt(lateral_accel / np.abs(kappa)))
        stop_at = np.asarray(stops, dtype=np.float64)
        wait = np.asarray(dwell, dtype=np.float64)
        if stop_at.shape != wait.shape:
            raise InvalidArgumentError("stops and dwell need one entry each per stop")
        inside = (stop_at > grid[0]) & (stop_at < grid[-1])
        stop_at, wait = stop_at[inside], wait[inside]
        stop_idx = np.clip(np.round((stop_at - start) / step).astype(np.int64), 1, len(grid) - 2)
        v[stop_idx] = 0.0
        for i in range(1, len(v)):  # acceleration limit, forwards
            v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * accel * step))
        for i in range(len(v) - 2, -1, -1):  # braking limit, backwards
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * brake * step))
        ds = np.diff(grid)
        dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-9)
        t = np.concatenate([[0.0], np.cumsum(dt)])
        s = grid
        for i, w in sorted(zip(stop_idx.tolist(), wait.tolist(), strict=True), reverse=True):
            t = np.concatenate([t[: i + 1], t[i:] + w])  # stand still for w seconds at s[i]
            s = np.concatenate([s[: i + 1], s[i:]])
        return cls(path, t, s)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def arc_at(self, t: npt.ArrayLike) -> F64:
        return np.interp(np.asarray(t, dtype=np.float64), self.t, self.s)

    def kinematics(self, t: npt.ArrayLike, h: float = 0.25) -> tuple[F64, F64, F64]:
        """Speed (m/s), acceleration along the path and lateral acceleration (m/s^2, left
        positive) at times ``t``, by central differences over ``h`` seconds."""
        speed, accel, s = differences(self.arc_at, t, h, self.duration)
        *_, kappa = self.path.at(s)
        return speed, accel, speed * speed * kappa

    def pose(self, t: npt.ArrayLike) -> tuple[F64, F64, F64]:
        """x, y and heading at times ``t`` (seconds)."""
        x, y, h, _ = self.path.at(self.arc_at(t))
        return x, y, h


@dataclass(frozen=True)
class Odometry:
    """Odometry poses at ``t``: x, y, heading in the odom frame (starts at the origin)."""

    t: F64
    x: F64
    y: F64
    yaw: F64
    speed: F64
    yaw_rate: F64


def wheel_odometry(
    t: F64,
    x: F64,
    y: F64,
    yaw: F64,
    rng: np.random.Generator,
    *,
    scale_sd: float = 0.01,
    bias_sd: float = math.radians(0.03),
    speed_noise: float = 0.02,
    yaw_rate_noise: float = math.radians(0.1),
) -> Odometry:
    """Integrate measured speed and yaw rate from the true motion sampled at ``t``.

    Per run, the speed has a scale error (``scale_sd``, 1 % typical for wheel odometry) and
    the yaw rate a bias (``bias_sd`` rad/s); every sample adds white noise. Drift grows with
    distance and time, as it does in real logs.
    """
    dt = np.diff(t)
    speed = np.hypot(np.diff(x), np.diff(y)) / dt
    rate = np.diff(yaw) / dt
    scale = 1.0 + rng.normal(0.0, scale_sd)
    bias = rng.normal(0.0, bias_sd)
    moving = speed > 0.05
    m_speed = np.where(moving, speed * scale + rng.normal(0.0, speed_noise, len(dt)), 0.0)
    m_rate = np.where(moving, rate + bias + rng.normal(0.0, yaw_rate_noise, len(dt)), 0.0)
    o_yaw = np.concatenate([[0.0], np.cumsum(m_rate * dt)])
    mid = o_yaw[:-1] + 0.5 * m_rate * dt
    o_x = np.concatenate([[0.0], np.cumsum(m_speed * dt * np.cos(mid))])
    o_y = np.concatenate([[0.0], np.cumsum(m_speed * dt * np.sin(mid))])
    return Odometry(
        t=t,
        x=o_x,
        y=o_y,
        yaw=o_yaw,
        speed=np.concatenate([m_speed, m_speed[-1:]]),
        yaw_rate=np.concatenate([m_rate, m_rate[-1:]]),
    )

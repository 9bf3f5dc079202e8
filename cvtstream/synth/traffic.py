"""Moving traffic for a realistic fleet: cars, vans and trucks in the lanes, people on the
sidewalks.

Real drives share the street. Vehicles ahead of and behind the recording car, and beside it in
the next lane, hide part of every scan, differently each time a place is driven; oncoming and
crossing traffic passes by; people walk along the sidewalks. Everything here moves between
sweeps (each sweep sees a snapshot at its middle) and is drawn per session from (seed, session),
so the same config writes the same bytes.

Street traffic keeps to its lane at the lane's speed, so vehicles of one lane never run into
each other; vehicles of crossing streets pass through each other inside intersections, and
none comes within reach of the recording car, which has its own companions instead: vehicles
that follow its route a varying distance ahead or behind, in its lane or the next one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.synth.motion import Path
from cvtstream.synth.routes import SessionPlan, lane_path
from cvtstream.synth.scene import Cylinders, Ellipsoids, Prisms, Scene
from cvtstream.synth.town import CURB, ROAD_HALF_WIDTH, StreetGrid, _sides

__all__ = ["Traffic", "generate_traffic"]

F64 = npt.NDArray[np.float64]
_CLEAR = 8.0  # street traffic keeps this far (plan distance) from the recording car
_SAME_LANE = 45.0  # ... and this far ahead or behind it in its own lane


@dataclass(frozen=True)
class _Shapes:
    """Vehicle shapes: length, width, body top, cabin length, shift back and top (0: none)."""

    length: F64
    width: F64
    top: F64
    cab_len: F64
    cab_back: F64
    cab_top: F64
    refl: F64

    def take(self, idx: npt.ArrayLike) -> _Shapes:
        i = np.asarray(idx)
        return _Shapes(*(getattr(self, f)[i] for f in self.__dataclass_fields__))

    def prisms(self, x: F64, y: F64, yaw: F64) -> Prisms:
        """Body and cabin prisms of these vehicles standing at (x, y), heading ``yaw``."""
        n = len(x)
        body = Prisms(x, y, np.full(n, 0.25), self.top, self.refl, self.length / 2,
                      self.width / 2, yaw)  # fmt: skip
        cab = np.flatnonzero(self.cab_top > 0)
        c, s = np.cos(yaw[cab]), np.sin(yaw[cab])
        cabin = Prisms(
            x[cab] - self.cab_back[cab] * c,
            y[cab] - self.cab_back[cab] * s,
            self.top[cab],
            self.cab_top[cab],
            self.refl[cab] * 0.6,
            self.cab_len[cab] / 2,
            self.width[cab] / 2 - 0.08,
            yaw[cab],
        )
        return Prisms.concat([body, cabin])


def _shapes(n: int, rng: np.random.Generator) -> _Shapes:
    """Cars (body and cabin), about 12 % vans and 6 % trucks and buses (tall boxes)."""
    kind = rng.choice(3, size=n, p=[0.82, 0.12, 0.06])
    length = np.choose(kind, [rng.uniform(3.8, 5.0, n), rng.uniform(5.0, 6.5, n),
                              rng.uniform(7.5, 12.0, n)])  # fmt: skip
    width = np.choose(kind, [rng.uniform(1.7, 1.95, n), rng.uniform(1.9, 2.1, n),
                             rng.uniform(2.4, 2.55, n)])  # fmt: skip
    top = np.choose(kind, [rng.uniform(0.85, 1.05, n), rng.uniform(2.0, 2.7, n),
                           rng.uniform(2.9, 3.8, n)])  # fmt: skip
    car = kind == 0
    cab_len = length * rng.uniform(0.45, 0.6, n)
    return _Shapes(
        length=length,
        width=width,
        top=top,
        cab_len=cab_len,
        cab_back=(length - cab_len) / 2 * rng.uniform(0.0, 0.6, n),
        cab_top=np.where(car, top + rng.uniform(0.45, 0.6, n), 0.0),
        refl=rng.uniform(0.1, 0.8, n),
    )


@dataclass(frozen=True)
class _Street:
    """Street traffic: vehicles on straight lane lines, each ``s0`` metres along a line of
    ``span`` metres at t = 0, moving at ``speed`` (wrapping round at the line's end)."""

    along_x: npt.NDArray[np.bool_]
    line: F64  # the lane's lateral coordinate (y for streets along x, x for the others)
    lo: F64  # where the line starts
    span: F64
    sign: F64  # +1: towards larger coordinates
    s0: F64
    speed: F64
    shapes: _Shapes

    def at(self, t: float) -> tuple[F64, F64, F64]:
        u = self.lo + np.where(
            self.sign > 0,
            np.mod(self.s0 + self.speed * t, self.span),
            self.span - np.mod(self.s0 + self.speed * t, self.span),
        )
        x = np.where(self.along_x, u, self.line)
        y = np.where(self.along_x, self.line, u)
        yaw = np.where(self.along_x, np.where(self.sign > 0, 0.0, math.pi),
                       np.where(self.sign > 0, math.pi / 2, -math.pi / 2))  # fmt: skip
        return x, y, yaw


@dataclass(frozen=True)
class _Walkers:
    """People walking to and fro along a sidewalk stretch from (x0, y0) along (ux, uy)."""

    x0: F64
    y0: F64
    ux: F64
    uy: F64
    span: F64
    s0: F64
    speed: F64
    r: F64
    top: F64
    refl: F64

    def at(self, t: float) -> Cylinders:
        s = np.abs(np.mod(self.s0 + self.speed * t, 2 * self.span) - self.span)  # to and fro
        return Cylinders(
            self.x0 + self.ux * s,
            self.y0 + self.uy * s,
            np.full_like(s, CURB),
            self.top,
            self.refl,
            self.r,
        )


@dataclass(frozen=True)
class _Companions:
    """Vehicles following the recording car's route: ``gap`` metres of arc ahead (negative:
    behind), swinging by ``swing`` metres over ``period`` seconds, on ``paths[k]``."""

    paths: tuple[Path, ...]
    ratio: F64  # arc length scale from the recording car's path to each companion's
    own_lane: npt.NDArray[np.bool_]
    gap: F64
    swing: F64
    period: F64
    phase: F64
    shapes: _Shapes


@dataclass(frozen=True)
class Traffic:
    """One session's moving traffic: :meth:`at` gives the snapshot near the recording car."""

    plan: SessionPlan
    street: _Street
    walkers: _Walkers
    companions: _Companions

    def companions_at(self, t: float) -> tuple[F64, F64, F64, npt.NDArray[np.int64]]:
        """Plan position and heading of the companions on the road at ``t``, and which."""
        c = self.companions
        s_ego = float(self.plan.drive.arc_at(t))
        xs, ys, yaws = [], [], []
        keep = []
        for k, path in enumerate(c.paths):
            gap = c.gap[k] + c.swing[k] * math.sin(2 * math.pi * t / c.period[k] + c.phase[k])
            s = min(max(s_ego * c.ratio[k] + gap, 0.0), path.total)
            if c.own_lane[k] and abs(s - s_ego) < 7.0:  # held up at the route's ends
                continue
            x, y, h, _ = path.at(s)
            xs.append(float(x))
            ys.append(float(y))
            yaws.append(float(h))
            keep.append(k)
        return np.array(xs), np.array(ys), np.array(yaws), np.array(keep, dtype=np.int64)

    def at(self, t: float, reach: float) -> Scene:
        """Vehicles and people within ``reach`` metres of the recording car at time ``t``."""
        ex, ey, eyaw = (float(v) for v in self.plan.drive.pose(t))
        cx, cy, cyaw, which = self.companions_at(t)
        x, y, yaw = self.street.at(t)
        dx, dy = x - ex, y - ey
        dist = np.hypot(dx, dy)
        ahead = dx * math.cos(eyaw) + dy * math.sin(eyaw)
        side = -dx * math.sin(eyaw) + dy * math.cos(eyaw)
        same_way = np.cos(yaw - eyaw) > 0.7
        keep = (dist < reach) & (dist > _CLEAR)
        keep &= ~(same_way & (np.abs(side) < 1.6) & (np.abs(ahead) < _SAME_LANE))
        if len(cx):
            near_companion = np.hypot(x[:, None] - cx, y[:, None] - cy).min(axis=1) < 7.0
            keep &= ~near_companion
        idx = np.flatnonzero(keep)
        cars = self.street.shapes.take(idx).prisms(x[idx], y[idx], yaw[idx])
        mates = self.companions.shapes.take(which).prisms(cx, cy, cyaw)
        people = self.walkers.at(t)
        near = np.flatnonzero(np.hypot(people.cx - ex, people.cy - ey) < reach)
        return Scene(
            prisms=Prisms.concat([cars, mates]),
            cylinders=people.take(near),
            ellipsoids=Ellipsoids.concat([]),
        )


def _street_traffic(grid: StreetGrid, rng: np.random.Generator) -> _Street:
    mean_gap = rng.uniform(25.0, 90.0)  # this day's traffic density, per lane
    cols: dict[str, list[F64]] = {k: [] for k in ("along_x", "line", "lo", "span", "sign", "s0",
                                                  "speed")}  # fmt: skip
    for along_x, lines, cross in ((True, grid.ys, grid.xs), (False, grid.xs, grid.ys)):
        lo = float(cross[0]) - ROAD_HALF_WIDTH
        span = float(cross[-1] - cross[0]) + 2 * ROAD_HALF_WIDTH
        for line in lines.tolist():
            for sign in (1.0, -1.0):
                for lane in (0, 1):
                    gaps = 8.0 + rng.exponential(mean_gap, int(span / 8.0) + 1)
                    s0 = np.cumsum(gaps)
                    s0 = s0[s0 < span]
                    n = len(s0)
                    # Right-hand traffic: along x moving +x keeps right, that is to -y.
                    off = StreetGrid.lane_offset(lane) * (-sign if along_x else sign)
                    cols["along_x"].append(np.full(n, along_x, dtype=np.float64))
                    cols["line"].append(np.full(n, line + off))
                    cols["lo"].append(np.full(n, lo))
                    cols["span"].append(np.full(n, span))
                    cols["sign"].append(np.full(n, sign))
                    cols["s0"].append(s0)
                    cols["speed"].append(np.full(n, rng.uniform(6.0, 13.0)))
    flat = {k: np.concatenate(v) for k, v in cols.items()}
    return _Street(
        along_x=flat["along_x"] > 0.5,
        line=flat["line"],
        lo=flat["lo"],
        span=flat["span"],
        sign=flat["sign"],
        s0=flat["s0"],
        speed=flat["speed"],
        shapes=_shapes(len(flat["s0"]), rng),
    )


def _walkers(grid: StreetGrid, rng: np.random.Generator) -> _Walkers:
    mean_gap = rng.uniform(20.0, 70.0)  # metres of sidewalk per person, this day
    parts: list[F64] = []
    for i in range(len(grid.xs) - 1):
        for j in range(len(grid.ys) - 1):
            x0, x1 = grid.xs[i] + ROAD_HALF_WIDTH, grid.xs[i + 1] - ROAD_HALF_WIDTH
            y0, y1 = grid.ys[j] + ROAD_HALF_WIDTH, grid.ys[j + 1] - ROAD_HALF_WIDTH
            for start, along, length in _sides(float(x0), float(y0), float(x1), float(y1)):
                n = int(rng.poisson(length / mean_gap))
                inward = np.array([-along[1], along[0]])
                depth = rng.uniform(0.8, 2.7, n)
                p = start[None, :] + inward[None, :] * depth[:, None]
                parts.append(
                    np.column_stack(
                        [p, np.tile(along, (n, 1)), np.full(n, length), rng.uniform(0, length, n)]
                    )
                )
    a = np.concatenate(parts) if parts else np.zeros((0, 6))
    n = len(a)
    speed = rng.uniform(0.9, 1.7, n) * np.where(rng.random(n) < 0.2, 0.0, 1.0)
    return _Walkers(
        x0=a[:, 0],
        y0=a[:, 1],
        ux=a[:, 2],
        uy=a[:, 3],
        span=a[:, 4],
        s0=a[:, 5],
        speed=speed,
        r=rng.uniform(0.2, 0.3, n),
        top=CURB + rng.uniform(1.5, 1.9, n),
        refl=rng.uniform(0.15, 0.5, n),
    )


def _companions(grid: StreetGrid, plan: SessionPlan, rng: np.random.Generator) -> _Companions:
    n = int(rng.choice(4, p=[0.15, 0.35, 0.3, 0.2]))
    own = plan.drive.path
    other = lane_path(grid, plan.nodes, 1 - plan.lane)
    paths: list[Path] = []
    ratio, gap, swing, own_lane = [], [], [], []
    for _ in range(n):
        next_lane = rng.random() < 0.5
        paths.append(other if next_lane else own)
        ratio.append(other.total / own.total if next_lane else 1.0)
        a = rng.uniform(0.0, 4.0)
        if next_lane:  # beside is fine there: 2.9 m apart
            g = rng.uniform(-25.0, 25.0)
        else:
            g = rng.uniform(8.0 + a, 30.0) * (1.0 if rng.random() < 0.6 else -1.0)
        gap.append(g)
        swing.append(a)
        own_lane.append(not next_lane)
    return _Companions(
        paths=tuple(paths),
        ratio=np.array(ratio),
        own_lane=np.array(own_lane, dtype=np.bool_),
        gap=np.array(gap),
        swing=np.array(swing),
        period=rng.uniform(15.0, 60.0, n),
        phase=rng.uniform(0.0, 2 * math.pi, n),
        shapes=_shapes(n, rng),
    )


def generate_traffic(grid: StreetGrid, seed: int, plan: SessionPlan) -> Traffic:
    """Session ``plan.index``'s traffic, deterministic in (seed, session)."""
    rng = np.random.default_rng([seed, 10, plan.index])
    return Traffic(
        plan=plan,
        street=_street_traffic(grid, rng),
        walkers=_walkers(grid, rng),
        companions=_companions(grid, plan, rng),
    )

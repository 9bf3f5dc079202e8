"""Cast one LiDAR sweep into a scene: every beam of every firing, from where the sensor was then.

The sensor moves during a sweep, so each firing (column) has its own origin and heading. For
speed the work is split the way the geometry allows: a column's rays all share one horizontal
direction, so a primitive is first intersected in plan (one 2-D interval per column and
primitive), and only then clipped in height per beam (one slope per beam and column: the
vehicle pitches and rolls, which tilts every beam by its own amount). Primitives are
matched to the columns that can see them by their angular extent, so a sweep costs in
proportion to what is visible, not to beams x columns x primitives. The nearest hit per ray is
found by one ``minimum.reduceat`` over integer keys that carry distance and intensity together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.synth.scene import Cylinders, Ellipsoids, Prisms, Scene, _Primitives
from cvtstream.synth.sensors import SensorModel

__all__ = ["Sweep", "cast_sweep"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

_NO_HIT = np.int64(np.iinfo(np.int64).max)
_MM = 1000.0  # keys hold horizontal distance in millimetres, intensity in the low 8 bits
_REFERENCE_REFLECTIVITY = 0.5


@dataclass(frozen=True)
class Sweep:
    """One revolution as the sensor measured it: ``ranges`` [beams, steps] metres (0 = no
    return) and ``intensity`` [beams, steps] 0-255, rows top beam first, columns in firing
    order."""

    ranges: npt.NDArray[np.float32]
    intensity: npt.NDArray[np.uint8]

    @property
    def returns(self) -> int:
        return int(np.count_nonzero(self.ranges))


def _columns(q: F64, lo: F64, width: F64) -> tuple[I64, I64]:
    """Pairs (primitive, column) whose column angle ``q`` lies in [lo, lo + width] (mod 2 pi)."""
    n = q.shape[0]
    full = width >= 2.0 * math.pi
    starts, stops, owner = [], [], []
    for shift in (-2.0 * math.pi, 0.0, 2.0 * math.pi):
        a = np.searchsorted(q, lo + shift, side="left")
        b = np.searchsorted(q, lo + width + shift, side="right")
        if shift == 0.0:
            a = np.where(full, 0, a)
            b = np.where(full, n, b)
        else:
            b = np.where(full, a, b)
        starts.append(a)
        stops.append(b)
        owner.append(np.arange(lo.shape[0]))
    start = np.concatenate(starts)
    count = np.maximum(np.concatenate(stops) - start, 0)
    prim = np.repeat(np.concatenate(owner), count)
    total = int(count.sum())
    first = np.cumsum(count) - count
    cols = np.arange(total) - np.repeat(first - start, count)
    return prim, cols


def _candidates(
    prims: _Primitives, mid: F64, spread: float, q: F64, theta0: float
) -> tuple[I64, I64]:
    """(primitive, column) pairs worth testing: columns inside the primitive's angular extent
    seen from the sweep's middle origin, widened for how far the origin moves in the sweep."""
    dx, dy = prims.cx - mid[0], prims.cy - mid[1]
    dist = np.hypot(dx, dy)
    reach = prims.radius + spread
    with np.errstate(divide="ignore", invalid="ignore"):
        half = np.where(dist > reach, np.arcsin(np.clip(reach / dist, 0.0, 1.0)), math.pi)
    phi = np.arctan2(dy, dx)
    lo = np.mod(theta0 - (phi + half), 2.0 * math.pi)
    return _columns(q, lo, 2.0 * half + 1e-9)


def _keys(d: F64, strength: F64) -> I64:
    """Sortable key: horizontal distance (mm) above, intensity 0-255 in the low byte."""
    mm = np.fmin(np.round(d * _MM), 2.0**52).astype(np.int64)  # fmin: NaN (no hit) -> cap
    level = np.clip(np.round(strength * 255.0), 1, 255).astype(np.int64)
    return (mm << 8) | level


def _extruded(
    col: I64,
    d_in: F64,
    d_out: F64,
    cos_h: F64,
    zmin: F64,
    zmax: F64,
    refl: F64,
    z0: float,
    ray: _Rays,
) -> I64:
    """Keys [pairs, beams] for plan intervals [d_in, d_out] clipped to heights [zmin, zmax]."""
    inv_slope = ray.inv_slope[col]
    a = (zmin - z0)[:, None] * inv_slope
    b = (zmax - z0)[:, None] * inv_slope
    zlo = np.minimum(a, b)
    zhi = np.maximum(a, b)
    entry = np.maximum(d_in[:, None], zlo)
    exit_ = np.minimum(d_out[:, None], zhi)
    hit = (entry <= exit_) & (entry > 0.05)
    through_cap = zlo > d_in[:, None]  # entered through the top (or bottom) face
    cos_i = np.where(through_cap, ray.sin_abs[col], cos_h[:, None] * ray.cos_e[col])
    keys = _keys(entry, refl[:, None] * cos_i)
    keys[~hit] = _NO_HIT
    return keys


@dataclass(frozen=True)
class _Rays:
    """One sweep's rays: per column and beam the slope of the ray in the world (elevation
    after the vehicle's tilt), per column the origin and horizontal direction."""

    inv_slope: F64  # [steps, beams] 1 / tan(world elevation)
    slope: F64
    cos_e: F64
    sin_abs: F64
    ox: F64  # [steps]
    oy: F64
    ux: F64
    uy: F64


def _prisms(p: Prisms, prim: I64, col: I64, z0: float, ray: _Rays) -> tuple[I64, I64]:
    c, s = np.cos(p.yaw[prim]), np.sin(p.yaw[prim])
    wx, wy = ray.ox[col] - p.cx[prim], ray.oy[col] - p.cy[prim]
    lx, ly = c * wx + s * wy, -s * wx + c * wy  # origin in the prism's frame
    vx, vy = c * ray.ux[col] + s * ray.uy[col], -s * ray.ux[col] + c * ray.uy[col]
    hx, hy = p.hx[prim], p.hy[prim]
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iy = 1.0 / vx, 1.0 / vy
        t1x, t2x = (-hx - lx) * ix, (hx - lx) * ix
        t1y, t2y = (-hy - ly) * iy, (hy - ly) * iy
    nx, fx = np.minimum(t1x, t2x), np.maximum(t1x, t2x)
    ny, fy = np.minimum(t1y, t2y), np.maximum(t1y, t2y)
    d_in = np.maximum(nx, ny)
    d_out = np.minimum(fx, fy)
    keep = np.flatnonzero((d_in < d_out) & (d_out > 0.0))
    cos_h = np.where(nx > ny, np.abs(vx), np.abs(vy))[keep]
    k = prim[keep]
    c = col[keep]
    keys = _extruded(
        c, d_in[keep], d_out[keep], cos_h, p.zmin[k], p.zmax[k], p.reflectivity[k], z0, ray
    )
    return keys, c


def _cylinders(p: Cylinders, prim: I64, col: I64, z0: float, ray: _Rays) -> tuple[I64, I64]:
    wx, wy = ray.ox[col] - p.cx[prim], ray.oy[col] - p.cy[prim]
    b = wx * ray.ux[col] + wy * ray.uy[col]
    r = p.r[prim]
    disc = b * b - (wx * wx + wy * wy - r * r)
    keep = np.flatnonzero(disc > 0.0)
    root = np.sqrt(disc[keep])
    d_in, d_out = -b[keep] - root, -b[keep] + root
    k = prim[keep]
    c = col[keep]
    keys = _extruded(
        c, d_in, d_out, root / r[keep], p.zmin[k], p.zmax[k], p.reflectivity[k], z0, ray
    )
    return keys, c


def _ellipsoids(
    p: Ellipsoids,
    prim: I64,
    col: I64,
    z0: float,
    ray: _Rays,
    rng: np.random.Generator | None,
) -> tuple[I64, I64]:
    wx, wy = ray.ox[col] - p.cx[prim], ray.oy[col] - p.cy[prim]
    r = p.r[prim]
    # Coarse cull in plan first: the vertical circle through the crown's widest point.
    b2 = wx * ray.ux[col] + wy * ray.uy[col]
    keep = np.flatnonzero(b2 * b2 - (wx * wx + wy * wy - r * r) > 0.0)
    prim, col, wx, wy, r = prim[keep], col[keep], wx[keep], wy[keep], r[keep]
    rz = 0.5 * (p.zmax[prim] - p.zmin[prim])
    h = z0 - 0.5 * (p.zmax[prim] + p.zmin[prim])
    ir2, irz2 = 1.0 / (r * r), 1.0 / (rz * rz)
    s = ray.slope[col]
    wu = (wx * ray.ux[col] + wy * ray.uy[col])[:, None]
    a = ir2[:, None] + s * s * irz2[:, None]
    bq = 2.0 * (wu * ir2[:, None] + s * (h * irz2)[:, None])
    cq = ((wx * wx + wy * wy) * ir2 + h * h * irz2 - 1.0)[:, None]
    disc = bq * bq - 4.0 * a * cq
    with np.errstate(invalid="ignore"):
        root = np.sqrt(disc)
    d_in = (-bq - root) / (2.0 * a)
    d_out = (-bq + root) / (2.0 * a)
    hit = (disc > 0.0) & (d_in > 0.05)
    d = d_in
    if rng is not None:
        # Foliage: a ray passes with probability `porosity`, else stops somewhere inside,
        # mostly near the surface.
        u = rng.random(d_in.shape)
        pore = p.porosity[prim][:, None]
        hit &= u >= pore
        depth = ((u - pore) / np.maximum(1.0 - pore, 1e-6)) ** 2
        d = d_in + 0.4 * depth * (d_out - d_in)
    keys = _keys(d, 0.7 * p.reflectivity[prim][:, None] * np.ones_like(d))
    keys[~hit] = _NO_HIT
    return keys, col


def cast_sweep(
    scene: Scene,
    sensor: SensorModel,
    origins: npt.ArrayLike,
    headings: npt.ArrayLike,
    height: float,
    rng: np.random.Generator | None = None,
    *,
    pitch: npt.ArrayLike = 0.0,
    roll: npt.ArrayLike = 0.0,
) -> Sweep:
    """Measure one sweep: ``origins`` [steps, 2] (sensor x, y when each column fired) and
    ``headings`` [steps] (vehicle yaw then, radians), sensor ``height`` metres above the ground.
    ``pitch`` (nose up) and ``roll`` (left side up), radians, scalars or one per column, tilt
    the beams; angles this small leave the horizontal directions as they are.

    With ``rng`` the sensor's imperfections apply (range noise, dropout, porous foliage,
    returns fading with distance and weak reflectivity); without it the sweep is exact, which
    is what the tests of geometry need.
    """
    steps = sensor.azimuth_steps
    origin = np.asarray(origins, dtype=np.float64).reshape(steps, 2)
    heading = np.asarray(headings, dtype=np.float64).reshape(steps)
    az = sensor.azimuths
    tilt = np.broadcast_to(np.asarray(pitch, dtype=np.float64), az.shape) * np.cos(
        az
    ) + np.broadcast_to(np.asarray(roll, dtype=np.float64), az.shape) * np.sin(az)
    elev = np.radians(sensor.elevations_deg)[None, :] + tilt[:, None]  # [steps, beams]
    slope = np.tan(elev)
    slope = np.where(np.abs(slope) < 1e-9, 1e-9, slope)
    theta = heading + az  # world azimuth per column, falling (clockwise)
    ray = _Rays(
        inv_slope=1.0 / slope,
        slope=slope,
        cos_e=np.cos(elev),
        sin_abs=np.abs(np.sin(elev)),
        ox=origin[:, 0],
        oy=origin[:, 1],
        ux=np.cos(theta),
        uy=np.sin(theta),
    )
    q = theta[0] - theta  # rising from 0 to about 2 pi
    mid = origin.mean(axis=0)
    spread = float(np.hypot(*(origin - mid).T).max()) + 1e-6
    local = scene.near(float(mid[0]), float(mid[1]), sensor.max_range + spread)

    theta0 = float(theta[0])
    blocks: list[tuple[I64, I64]] = []  # (keys [pairs, beams], column of each pair)
    if len(local.prisms):
        prim, col = _candidates(local.prisms, mid, spread, q, theta0)
        blocks.append(_prisms(local.prisms, prim, col, height, ray))
    if len(local.cylinders):
        prim, col = _candidates(local.cylinders, mid, spread, q, theta0)
        blocks.append(_cylinders(local.cylinders, prim, col, height, ray))
    if len(local.ellipsoids):
        prim, col = _candidates(local.ellipsoids, mid, spread, q, theta0)
        blocks.append(_ellipsoids(local.ellipsoids, prim, col, height, ray, rng))

    down = slope < 0
    ground = _keys(np.where(down, -height / slope, 0.0), scene.ground_reflectivity * ray.sin_abs)
    best = np.where(down, ground, _NO_HIT)
    if blocks:
        keys = np.concatenate([k for k, _ in blocks])
        cols = np.concatenate([c for _, c in blocks])
        if cols.size:
            order = np.argsort(cols, kind="stable")
            cols = cols[order]
            starts = np.flatnonzero(np.r_[True, cols[1:] != cols[:-1]])
            reduced = np.minimum.reduceat(keys[order], starts, axis=0)
            where = cols[starts]
            best[where] = np.minimum(best[where], reduced)

    hit = best != _NO_HIT
    dist = (best >> 8).astype(np.float64) / _MM
    level = (best & 255).astype(np.float64)
    rng_range = dist / ray.cos_e
    if rng is not None:
        strength = level / 255.0
        fade = np.clip(strength / _REFERENCE_REFLECTIVITY, 1e-4, 1.0) ** 0.25
        hit &= rng_range <= sensor.max_range * fade
        hit &= rng.random(hit.shape) >= sensor.dropout
        rng_range = rng_range + rng.normal(0.0, sensor.range_noise, rng_range.shape)
        level = np.clip(level + rng.normal(0.0, 4.0, level.shape), 1.0, 255.0)
    hit &= (rng_range >= sensor.min_range) & (rng_range <= sensor.max_range)
    ranges = np.where(hit, rng_range, 0.0).astype(np.float32).T.copy()
    intensity = np.where(hit, np.round(level), 0).astype(np.uint8).T.copy()
    return Sweep(ranges=ranges, intensity=intensity)

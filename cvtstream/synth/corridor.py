"""A town generated around a real route: the streets the route drives, furnished on both sides.

The street grid of :mod:`~cvtstream.synth.town` cannot hold a real trajectory, so a route gets
a town of its own: its centre line is the route shifted half a lane to the left (the vehicle
keeps right), and along it, on both sides, street by street, come what real streets have:
parked cars in rows, poles and signs at the kerb, trees, fences, walls and hedges on the
property line, front gardens with bushes, buildings at varied setbacks, low things near the
road (bins, bollards, kerb posts). Streets the route drives again (its loops, its reverse
passes) are furnished once, on the first pass, so every revisit finds the same place; anything
that would stand in another street's road is left out.

A street is one of three kinds: residential (detached houses behind gardens, fences and
hedges), urban (closed rows of houses at the back of the sidewalk) and open (trees, hedges,
fields and far buildings). Between sessions the town changes as the grid town does: parked
cars, crowns and a few buildings (:meth:`Corridor.scene`). The ``realistic`` world adds the
small clutter and moving traffic (:class:`CorridorTraffic`); the ``classic`` one keeps
buildings, parked cars, poles and trees.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from cvtstream.synth.route import Route, RouteDrive
from cvtstream.synth.scene import Cylinders, Ellipsoids, Prisms, Scene, cylinders, ellipsoids
from cvtstream.synth.town import (
    CURB,
    LANE_WIDTH,
    _parked_cars,
    _rebuild,
    _seasons,
    _terrain,
    terrain_gradient,
)
from cvtstream.synth.traffic import _Shapes, _shapes

__all__ = ["Corridor", "CorridorTraffic", "corridor_traffic", "generate_corridor"]

F64 = npt.NDArray[np.float64]
_STEP = 1.0  # centre-line sample spacing, m
_SAME_STREET = 6.0  # a sample this close to an earlier pass's is that street again
_KINDS = ("residential", "urban", "open")
_CLEARANCE = 4.5  # m: the lowest a crown may hang over the road
_TRACK_CLEAR = 1.3  # m: nothing lower than the car's roof this close to the track
_PARKED = 0.8  # share of a street's parking taken on a given day (residential streets are full)


@dataclass(frozen=True)
class _Street:
    """A stretch of centre line with one character: samples ``lo`` to ``hi``."""

    lo: int
    hi: int
    kind: str
    half_width: float  # centre line to kerb, m
    sidewalk: float


@dataclass(frozen=True)
class Corridor:
    """The town of one route: what never changes, what changes between days, and the centre
    line (``centre`` [K, 2], ``tangent`` [K, 2]) with each sample's kerb distance."""

    seed: int
    realistic: bool
    centre: F64
    tangent: F64
    half_width: F64
    fixed: Scene
    buildings: Prisms
    building_group: npt.NDArray[np.int64]
    trunks: Cylinders
    crowns: Ellipsoids
    slots: F64
    terrain: F64

    def terrain_slope(self, x: npt.ArrayLike, y: npt.ArrayLike) -> tuple[F64, F64]:
        return terrain_gradient(self.terrain, x, y)

    def _rng(self, session: int, what: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 17, session, what])

    def scene(self, session: int) -> Scene:
        """The route's town as session ``session`` finds it (session 0: as generated)."""
        cars = _parked_cars(self.slots, self._rng(session, 0), share=_PARKED)
        if session == 0:
            buildings, trunks, crowns = self.buildings, self.trunks, self.crowns
        else:
            buildings = _rebuild(self.buildings, self.building_group, self._rng(session, 1))
            trunks, crowns = _seasons(self.trunks, self.crowns, self._rng(session, 2))
        return Scene(
            prisms=Prisms.concat([self.fixed.prisms, buildings, cars]),
            cylinders=Cylinders.concat([self.fixed.cylinders, trunks]),
            ellipsoids=Ellipsoids.concat([self.fixed.ellipsoids, crowns]),
            ground_reflectivity=self.fixed.ground_reflectivity,
        )


class _Rows:
    """Primitives placed in a street's frame: ``u`` along the centre line (metres from sample
    ``at``), ``v`` out from it on one side."""

    def __init__(self, corridor_centre: F64, tangent: F64) -> None:
        self.centre, self.tangent = corridor_centre, tangent
        self.prisms: list[tuple[float, ...]] = []
        self.prism_kind: list[int] = []  # 0 fixed, 1 building, 2 clutter
        self.groups: list[int] = []
        self.cylinders: list[tuple[float, ...]] = []
        self.cyl_kind: list[int] = []
        self.ellipsoids: list[tuple[float, ...]] = []
        self.ell_kind: list[int] = []
        self.slots: list[tuple[float, float, float]] = []

    def frame(self, at: int, side: float) -> tuple[F64, F64, F64, float]:
        p, t = self.centre[at], self.tangent[at]
        out = np.array([-t[1], t[0]]) * side
        return p, t, out, math.atan2(t[1], t[0])

    def prism(
        self,
        at: int,
        side: float,
        u: float,
        v: float,
        z0: float,
        z1: float,
        hu: float,
        hv: float,
        refl: float,
        kind: int,
        group: int = -1,
        turn: float = 0.0,
    ) -> None:
        p, t, out, yaw = self.frame(at, side)
        c = p + t * u + out * v
        self.prisms.append((c[0], c[1], z0, z1, refl, hu, hv, yaw + turn))
        self.prism_kind.append(kind)
        self.groups.append(group)

    def cylinder(
        self,
        at: int,
        side: float,
        u: float,
        v: float,
        z0: float,
        z1: float,
        r: float,
        refl: float,
        kind: int,
    ) -> None:
        p, t, out, _ = self.frame(at, side)
        c = p + t * u + out * v
        self.cylinders.append((c[0], c[1], z0, z1, refl, r))
        self.cyl_kind.append(kind)

    def ellipsoid(
        self,
        at: int,
        side: float,
        u: float,
        v: float,
        z0: float,
        z1: float,
        r: float,
        refl: float,
        porosity: float,
        kind: int,
    ) -> None:
        p, t, out, _ = self.frame(at, side)
        c = p + t * u + out * v
        self.ellipsoids.append((c[0], c[1], z0, z1, refl, r, porosity))
        self.ell_kind.append(kind)

    def slot(self, at: int, side: float, v: float) -> None:
        p, _, out, yaw = self.frame(at, side)
        c = p + out * v
        self.slots.append((float(c[0]), float(c[1]), yaw))


def _centre_line(route: Route) -> tuple[F64, F64]:
    """Samples every metre along the route, shifted half a lane left, and their tangents."""
    arc = route.arc
    s = np.arange(0.0, arc[-1], _STEP)
    keep = np.concatenate([[True], np.diff(arc) > 1e-6])
    x = np.interp(s, arc[keep], route.x[keep])
    y = np.interp(s, arc[keep], route.y[keep])
    # The tangent over +-4 m, so the GPS-like jitter of a pose file does not turn it.
    k = np.arange(len(s))
    a, b = np.clip(k - 4, 0, len(s) - 1), np.clip(k + 4, 0, len(s) - 1)
    t = np.stack([x[b] - x[a], y[b] - y[a]], axis=1)
    t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    left = np.stack([-t[:, 1], t[:, 0]], axis=1)
    centre = np.stack([x, y], axis=1) + left * (LANE_WIDTH / 2)
    return centre, t


def _first_pass(centre: F64) -> npt.NDArray[np.bool_]:
    """Per sample: whether no earlier pass of the route drove this street already."""
    tree = cKDTree(centre)
    new = np.ones(len(centre), dtype=np.bool_)
    for i, near in enumerate(tree.query_ball_point(centre, _SAME_STREET)):
        new[i] = not any(j < i - 3 * _SAME_STREET / _STEP for j in near)
    return new


def _streets(new: npt.NDArray[np.bool_], rng: np.random.Generator) -> list[_Street]:
    """The first-pass samples cut into streets of 40-160 m, each with its own character."""
    out: list[_Street] = []
    idx = np.flatnonzero(new)
    if len(idx) == 0:
        return out
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    for run in runs:
        lo, end = int(run[0]), int(run[-1]) + 1
        while lo < end:
            hi = min(end, lo + int(rng.uniform(40.0, 160.0) / _STEP))
            kind = str(rng.choice(_KINDS, p=[0.55, 0.25, 0.2]))
            half = {"urban": rng.uniform(4.5, 7.0), "residential": rng.uniform(3.8, 5.5),
                    "open": rng.uniform(3.5, 5.0)}[kind]  # fmt: skip
            out.append(_Street(lo, hi, kind, float(half), float(rng.uniform(1.5, 3.0))))
            lo = hi
    return out


def _furnish(
    rows: _Rows, street: _Street, side: float, rng: np.random.Generator, groups: list[int]
) -> None:
    """One side of one street."""
    w, walk = street.half_width, street.sidewalk
    kerb = w
    line = kerb + walk  # the property line
    lo, hi = street.lo, street.hi
    length = (hi - lo) * _STEP

    def at(u: float) -> int:
        return int(np.clip(lo + round(u / _STEP), lo, hi - 1))

    # The sidewalk slab (its edge is the kerb), in pieces that follow the bends.
    for u in np.arange(0.0, length, 8.0):
        rows.prism(at(u + 4.0), side, 0.0, kerb + walk / 2, 0.0, CURB, 4.2, walk / 2, 0.25, 0)
    # Parked cars in rows, where the road is wide enough for a parking strip.
    if w > 4.0 and rng.random() < 0.9:
        for u in np.arange(rng.uniform(0.0, 4.0), length - 3.0, 6.0):
            if rng.random() < 0.9:
                rows.slot(at(u), side, kerb - 1.1)
    # Street lamps and signs at the kerb.
    for u in np.arange(rng.uniform(3.0, 15.0), length, rng.uniform(22.0, 38.0)):
        rows.cylinder(at(u), side, 0.0, kerb + 0.5, 0.0, rng.uniform(6.0, 9.0), 0.11, 0.5, 0)
    # Street trees.
    if rng.random() < (0.5 if street.kind == "urban" else 0.75):
        for u in np.arange(rng.uniform(2.0, 8.0), length, rng.uniform(6.0, 12.0)):
            _tree(rows, at(u + rng.uniform(-0.5, 0.5)), side, kerb + rng.uniform(0.8, 1.6), rng)
    # Side streets: a gap in the row, furnished a block deep on both of its sides.
    crossings: list[tuple[float, float]] = []
    if street.kind != "open":
        c = rng.uniform(15.0, 70.0)
        while c < length - 20.0:
            width = rng.uniform(9.0, 14.0)
            crossings.append((c, c + width))
            _side_street(rows, at(c + width / 2), side, line, width, street.kind, rng, groups)
            c += width + rng.uniform(50.0, 130.0)
    # The property line and what stands behind it.
    u = rng.uniform(0.0, 6.0)
    while u < length - 4.0:
        cross = next(((a, b) for a, b in crossings if a - 2.0 < u + 8.0 and u < b + 2.0), None)
        if cross is not None:  # leave the side street's mouth open
            u = cross[1] + 2.0
            continue
        if street.kind == "urban":
            front = min(rng.uniform(10.0, 28.0), length - u)
            depth = rng.uniform(10.0, 16.0)
            height = rng.uniform(9.0, 22.0)
            setback = rng.uniform(0.0, 1.0)
            gap = rng.uniform(0.0, 2.0) if rng.random() < 0.3 else 0.0
        elif street.kind == "residential":
            front = min(rng.uniform(8.0, 16.0), length - u)
            depth = rng.uniform(8.0, 14.0)
            height = rng.uniform(5.0, 11.0)
            setback = rng.uniform(1.0, 6.0)
            gap = rng.uniform(3.0, 12.0)
        else:
            front = min(rng.uniform(10.0, 40.0), length - u)
            depth = rng.uniform(8.0, 20.0)
            height = rng.uniform(4.0, 12.0)
            setback = rng.uniform(12.0, 30.0)
            gap = rng.uniform(10.0, 40.0)
        mid = at(u + front / 2)
        if street.kind != "open" or rng.random() < 0.5:
            group = groups[-1] + 1 if groups else 0
            groups.append(group)
            refl = rng.uniform(0.2, 0.6)
            turn = math.radians(rng.uniform(-10.0, 10.0)) if rng.random() < 0.15 else 0.0
            rows.prism(
                mid,
                side,
                0.0,
                line + setback + depth / 2,
                CURB,
                CURB + height,
                front / 2,
                depth / 2,
                refl,
                1,
                group,
                turn,
            )
        if street.kind != "open" and rng.random() < 0.6:  # a second row behind the first
            back = line + setback + depth + rng.uniform(6.0, 16.0)
            bdepth = rng.uniform(8.0, 14.0)
            group = groups[-1] + 1 if groups else 0
            groups.append(group)
            rows.prism(mid, side, rng.uniform(-3.0, 3.0), back + bdepth / 2, CURB,
                       CURB + height * rng.uniform(0.6, 1.3), front * rng.uniform(0.3, 0.5),
                       bdepth / 2, rng.uniform(0.2, 0.6), 1, group)  # fmt: skip
            for _ in range(int(rng.integers(0, 3))):  # backyard trees
                _tree(rows, at(u + rng.uniform(0.0, front + gap)), side,
                      line + setback + depth + rng.uniform(1.5, 6.0), rng)  # fmt: skip
        if street.kind == "residential":
            _boundary(rows, at, u, front + gap, side, line, rng)
            _garden(rows, mid, side, line, setback, front, rng)
            if gap > 4.0 and rng.random() < 0.5:  # a tree or bushes between the houses
                _tree(rows, at(u + front + gap / 2), side, line + setback + rng.uniform(0, 6), rng)
        elif street.kind == "open":
            _boundary(rows, at, u, front + gap, side, line + rng.uniform(0.0, 3.0), rng)
            for _ in range(int(rng.integers(0, 4))):
                _tree(
                    rows,
                    at(u + rng.uniform(0.0, front + gap)),
                    side,
                    line + rng.uniform(2.0, 14.0),
                    rng,
                )
        u += front + gap
    # Low things near the road: bins on collection day, bollards, kerb posts, sign posts.
    for u in np.arange(rng.uniform(0.0, 10.0), length, rng.uniform(6.0, 20.0)):
        r = rng.random()
        if r < 0.35:
            rows.prism(
                at(u),
                side,
                0.0,
                kerb + rng.uniform(0.3, 1.0),
                CURB,
                CURB + rng.uniform(0.9, 1.3),
                0.3,
                0.3,
                rng.uniform(0.2, 0.6),
                2,
            )
        elif r < 0.6:
            rows.cylinder(
                at(u), side, 0.0, kerb + 0.35, CURB, CURB + rng.uniform(0.7, 1.1), 0.06, 0.5, 2
            )
        elif r < 0.85:
            v = kerb + rng.uniform(0.3, 0.8)
            top = rng.uniform(2.2, 3.0)
            rows.cylinder(at(u), side, 0.0, v, 0.0, top, 0.04, 0.4, 2)
            rows.prism(at(u), side, 0.0, v, top - 0.7, top, 0.35, 0.03, 0.9, 2)
        else:  # a bench, a cabinet, a bicycle stand
            rows.prism(
                at(u),
                side,
                0.0,
                line - rng.uniform(0.3, 0.8),
                CURB,
                CURB + rng.uniform(0.8, 1.5),
                rng.uniform(0.3, 1.0),
                0.25,
                0.35,
                2,
            )


def _side_street(rows: _Rows, at: int, side: float, line: float, width: float, kind: str,
                 rng: np.random.Generator, groups: list[int]) -> None:  # fmt: skip
    """Buildings, parked cars and trees along both sides of a side street leaving the route
    at sample ``at``, ``width`` wide between its building lines, about a block deep."""
    depth_out = rng.uniform(25.0, 45.0)
    for flank in (-1.0, 1.0):
        u_face = flank * width / 2  # the building line along the side street
        v = line + rng.uniform(0.0, 3.0)
        while v < line + depth_out:
            front = rng.uniform(8.0, 18.0)
            deep = rng.uniform(8.0, 14.0)
            setback = rng.uniform(0.0, 1.0) if kind == "urban" else rng.uniform(2.0, 6.0)
            group = groups[-1] + 1 if groups else 0
            groups.append(group)
            rows.prism(at, side, u_face + flank * (setback + deep / 2), v + front / 2, CURB,
                       CURB + rng.uniform(5.0, 16.0), deep / 2, front / 2,
                       rng.uniform(0.2, 0.6), 1, group)  # fmt: skip
            if rng.random() < 0.6:  # a car parked along the side street
                along = v + rng.uniform(2.0, front - 2.0)
                top = rng.uniform(1.3, 1.6)
                refl = rng.uniform(0.1, 0.8)
                rows.prism(at, side, u_face - flank * 1.2, along, 0.25, top, 0.9, 2.2, refl, 2)
            if rng.random() < 0.4:
                _tree(rows, at, side, v + front / 2, rng, u=u_face + flank * setback / 2)
            v += front + rng.uniform(1.0, 6.0)


def _tree(rows: _Rows, at: int, side: float, v: float, rng: np.random.Generator,
          u: float = 0.0) -> None:  # fmt: skip
    trunk_h = rng.uniform(1.8, 3.2)
    crown_r = rng.uniform(1.5, 3.5)
    crown_lo = trunk_h - 0.4
    rows.cylinder(at, side, u, v, 0.0, trunk_h, rng.uniform(0.12, 0.3), 0.3, 3)
    rows.ellipsoid(
        at,
        side,
        u,
        v,
        crown_lo,
        crown_lo + 2 * rng.uniform(1.4, 3.2),
        crown_r,
        0.35,
        rng.uniform(0.3, 0.55),
        3,
    )


def _boundary(
    rows: _Rows,
    at: Callable[[float], int],
    u: float,
    length: float,
    side: float,
    v: float,
    rng: np.random.Generator,
) -> None:
    """A fence, a wall or a hedge along the property line, with a gap for a gate or a drive."""
    r = rng.random()
    if r < 0.1:
        return
    gate = rng.uniform(0.0, max(length - 3.5, 0.1))
    pieces = [(0.0, gate), (gate + rng.uniform(2.5, 3.5), length)]
    for a, b in pieces:
        if b - a < 0.8:
            continue
        if r < 0.55:  # a fence or a wall
            top = CURB + rng.uniform(0.6, 1.5)
            rows.prism(
                at(u + (a + b) / 2),
                side,
                0.0,
                v + 0.1,
                CURB,
                top,
                (b - a) / 2,
                rng.uniform(0.05, 0.15),
                rng.uniform(0.2, 0.6),
                2,
            )
        else:  # a hedge
            rad = rng.uniform(0.4, 0.8)
            height = rng.uniform(0.7, 1.8)
            for w in np.arange(a + rad, b - rad, 1.3 * rad):
                rows.ellipsoid(
                    at(u + w),
                    side,
                    0.0,
                    v + rad,
                    CURB,
                    CURB + height,
                    rad,
                    0.4,
                    rng.uniform(0.25, 0.5),
                    2,
                )


def _garden(
    rows: _Rows,
    at: int,
    side: float,
    line: float,
    setback: float,
    front: float,
    rng: np.random.Generator,
) -> None:
    """Bushes, a small tree or a parked car in a front garden."""
    if setback < 2.0:
        return
    for _ in range(int(rng.integers(1, 7))):
        r = rng.uniform(0.4, min(1.5, setback / 2))
        rows.ellipsoid(
            at,
            side,
            rng.uniform(-front / 2, front / 2),
            line + rng.uniform(r, setback - r),
            CURB,
            CURB + rng.uniform(0.7, 2.4),
            r,
            0.38,
            rng.uniform(0.3, 0.55),
            2,
        )
    if setback > 5.0 and rng.random() < 0.3:  # a car in the drive
        rows.prism(
            at,
            side,
            rng.uniform(-front / 2, front / 2),
            line + setback / 2,
            0.25,
            rng.uniform(1.3, 1.6),
            2.2,
            0.9,
            rng.uniform(0.1, 0.8),
            2,
            turn=math.pi / 2,
        )


def _standing_alone(rows: F64, candidates: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Buildings that do not stand inside one placed before them (where two streets' rows
    meet): overlap is judged by the circles inscribed in the footprints."""
    keep = candidates.copy()
    idx = np.flatnonzero(candidates)
    if len(idx) < 2:
        return keep
    inner = np.minimum(rows[idx, 5], rows[idx, 6])
    tree = cKDTree(rows[idx, :2])
    for a, b in sorted(tree.query_pairs(2.0 * float(inner.max()))):
        gap = float(np.hypot(*(rows[idx[a], :2] - rows[idx[b], :2])))
        if keep[idx[a]] and keep[idx[b]] and gap < inner[a] + inner[b]:
            keep[idx[b]] = False
    return keep


def _prism_corners(rows: F64) -> F64:
    """The four corners and the edge midpoints of each prism row, [N, 8, 2]."""
    cx, cy, hx, hy, yaw = rows[:, 0], rows[:, 1], rows[:, 5], rows[:, 6], rows[:, 7]
    du = np.array([1, 1, -1, -1, 1, -1, 0, 0], dtype=np.float64)
    dv = np.array([1, -1, 1, -1, 0, 0, 1, -1], dtype=np.float64)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    u, v = hx[:, None] * du, hy[:, None] * dv
    return np.stack([cx[:, None] + c * u - s * v, cy[:, None] + s * u + c * v], axis=2)


def generate_corridor(seed: int, route: Route, realistic: bool) -> Corridor:
    """The town around ``route`` (deterministic in seed and route)."""
    rng = np.random.default_rng([seed, 16])
    centre, tangent = _centre_line(route)
    streets = _streets(_first_pass(centre), rng)
    half = np.full(len(centre), 4.5)
    rows = _Rows(centre, tangent)
    groups: list[int] = []
    for street in streets:
        half[street.lo : street.hi] = street.half_width
        for side in (1.0, -1.0):
            _furnish(rows, street, side, rng, groups)
    # A repeated pass's samples take the width of the street they drive again.
    tree = cKDTree(centre)
    first = _first_pass(centre)
    if first.any() and not first.all():
        ftree = cKDTree(centre[first])
        _, j = ftree.query(centre[~first])
        half[~first] = half[first][j]

    # Anything standing in another street's road is left out: prisms by their corners and edge
    # midpoints (the sidewalk slabs may reach to the kerb), round things by their rim.
    prism_rows = np.asarray(rows.prisms, dtype=np.float64).reshape(-1, 8)
    pkind = np.asarray(rows.prism_kind, dtype=np.int64)
    pgroup = np.asarray(rows.groups, dtype=np.int64)
    corners = _prism_corners(prism_rows).reshape(-1, 2)
    margin = np.where(pkind == 0, -0.3, 0.2)
    dist, near = tree.query(corners)
    ok = (dist.reshape(-1, 8) >= half[near].reshape(-1, 8) + margin[:, None]).all(axis=1)
    # ... and nothing low within reach of the track itself, wherever the real car drove.
    track = cKDTree(np.stack([route.x, route.y], axis=1))
    low = prism_rows[:, 3] > 0.2  # the sidewalk slabs may pass under the mirrors
    ok &= ~low | (track.query(corners)[0].reshape(-1, 8) >= _TRACK_CLEAR).all(axis=1)
    cyl = np.asarray(rows.cylinders, dtype=np.float64).reshape(-1, 6)
    ckind = np.asarray(rows.cyl_kind, dtype=np.int64)
    if len(cyl):
        d_c, n_c = tree.query(cyl[:, :2])
        ok_c = (d_c - cyl[:, 5] >= half[n_c] + 0.1) & (
            track.query(cyl[:, :2])[0] - cyl[:, 5] >= _TRACK_CLEAR
        )
    else:
        ok_c = np.zeros(0, dtype=np.bool_)
    ell = np.asarray(rows.ellipsoids, dtype=np.float64).reshape(-1, 7)
    ekind = np.asarray(rows.ell_kind, dtype=np.int64)
    if len(ell):
        d_e, n_e = tree.query(ell[:, :2])
        reach = np.where(ekind == 3, 0.5, ell[:, 5])
        ok_e = (d_e - reach >= half[n_e] + 0.1) & (
            (track.query(ell[:, :2])[0] - reach >= _TRACK_CLEAR) | (ell[:, 2] > _CLEARANCE - 1.0)
        )
    else:
        ok_e = np.zeros(0, dtype=np.bool_)
    slots = np.asarray(rows.slots, dtype=np.float64).reshape(-1, 3)
    if len(slots):
        d_s, n_s = tree.query(slots[:, :2])
        slots = slots[(d_s >= half[n_s] - 1.6) & (track.query(slots[:, :2])[0] >= 2.4)]

    clutter = -1 if realistic else 2  # the classic world keeps no small clutter
    keep_p = ok & (pkind != clutter)
    keep_c = ok_c & (ckind != clutter)
    keep_e = ok_e & (ekind != clutter)
    fixed_p = prism_rows[keep_p & (pkind != 1)]
    build = keep_p & (pkind == 1)
    trunk = keep_c & (ckind == 3)
    crown = keep_e & (ekind == 3)
    # A tree needs its trunk and its crown: keep both or neither.
    tree_ids = np.flatnonzero(ckind == 3)
    crown_ids = np.flatnonzero(ekind == 3)
    both = trunk[tree_ids] & crown[crown_ids]
    trunk[tree_ids], crown[crown_ids] = both, both
    trunks, crowns = cyl[trunk], ell[crown]
    # Crowns over the road are pruned from below to clear traffic, as street trees are.
    if len(crowns):
        d_t, n_t = tree.query(crowns[:, :2])
        over = crowns[:, 5] - (d_t - half[n_t]) > 0.3
        lift = np.where(over, np.maximum(_CLEARANCE - crowns[:, 2], 0.0), 0.0)
        crowns[:, 2] += lift
        crowns[:, 3] += lift
    build &= _standing_alone(prism_rows, build)
    _, group = np.unique(pgroup[build], return_inverse=True)
    return Corridor(
        seed=seed,
        realistic=realistic,
        centre=centre,
        tangent=tangent,
        half_width=half,
        fixed=Scene(
            prisms=Prisms(*fixed_p.T),
            cylinders=cylinders(cyl[keep_c & (ckind != 3)].tolist()),
            ellipsoids=ellipsoids(ell[keep_e & (ekind != 3)].tolist()),
        ),
        buildings=Prisms(*prism_rows[build].T),
        building_group=group.astype(np.int64),
        trunks=Cylinders(*trunks.T),
        crowns=Ellipsoids(*crowns.T),
        slots=slots,
        terrain=_terrain(rng),
    )


@dataclass(frozen=True)
class CorridorTraffic:
    """One session's moving traffic on a route's streets: vehicles in both lanes of the centre
    line and people on the sidewalks, each moving at its own speed."""

    drive: RouteDrive
    corridor: Corridor
    s0: F64  # where each vehicle is at t = 0, metres along the centre line
    speed: F64  # signed: positive moves with the centre line (the right-hand lane)
    walker_s0: F64
    walker_speed: F64
    walker_v: F64  # signed offset across the centre line
    walker_r: F64
    shapes: _Shapes

    def at(self, t: float, reach: float) -> Scene:
        """Vehicles and people within ``reach`` metres of the recording car at time ``t``."""
        c = self.corridor
        n = len(c.centre)
        ex, ey, eyaw = (float(v) for v in self.drive.pose(t))
        span = n * _STEP
        s = np.mod(self.s0 + self.speed * t, span)
        k = np.clip((s / _STEP).astype(np.int64), 0, n - 1)
        off = np.where(self.speed > 0, -LANE_WIDTH / 2, LANE_WIDTH / 2)
        tang = c.tangent[k]
        left = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
        xy = c.centre[k] + left * off[:, None]
        yaw = np.arctan2(tang[:, 1], tang[:, 0]) + np.where(self.speed > 0, 0.0, math.pi)
        d = np.hypot(xy[:, 0] - ex, xy[:, 1] - ey)
        ahead = (xy[:, 0] - ex) * math.cos(eyaw) + (xy[:, 1] - ey) * math.sin(eyaw)
        same_way = np.cos(yaw - eyaw) > 0.7
        keep = (d < reach) & (d > 7.0) & ~(same_way & (d < 20.0) & (np.abs(ahead) < 20.0))
        idx = np.flatnonzero(keep)
        cars = self.shapes.take(idx).prisms(xy[idx, 0], xy[idx, 1], yaw[idx])
        ws = np.mod(self.walker_s0 + self.walker_speed * t, span)
        wk = np.clip((ws / _STEP).astype(np.int64), 0, n - 1)
        wt = c.tangent[wk]
        wl = np.stack([-wt[:, 1], wt[:, 0]], axis=1)
        v = np.sign(self.walker_v) * (c.half_width[wk] + np.abs(self.walker_v))
        wxy = c.centre[wk] + wl * v[:, None]
        near = np.flatnonzero(np.hypot(wxy[:, 0] - ex, wxy[:, 1] - ey) < reach)
        people = Cylinders(
            wxy[near, 0],
            wxy[near, 1],
            np.full(len(near), CURB),
            CURB + 1.7 + 0.0 * near,
            np.full(len(near), 0.3),
            self.walker_r[near],
        )
        return Scene(prisms=cars, cylinders=people, ellipsoids=Ellipsoids.concat([]))


def corridor_traffic(
    corridor: Corridor, drive: RouteDrive, seed: int, session: int
) -> CorridorTraffic:
    """Session ``session``'s traffic, deterministic in (seed, session)."""
    rng = np.random.default_rng([seed, 19, session])
    span = len(corridor.centre) * _STEP
    cars = int(rng.poisson(span / rng.uniform(40.0, 120.0)))
    walkers = int(rng.poisson(span / rng.uniform(25.0, 80.0)))
    return CorridorTraffic(
        drive=drive,
        corridor=corridor,
        s0=rng.uniform(0.0, span, cars),
        speed=rng.uniform(6.0, 13.0, cars) * np.where(rng.random(cars) < 0.5, 1.0, -1.0),
        walker_s0=rng.uniform(0.0, span, walkers),
        walker_speed=rng.uniform(0.9, 1.7, walkers)
        * rng.choice([-1.0, 0.0, 1.0], walkers, p=[0.4, 0.2, 0.4]),
        walker_v=rng.uniform(0.5, 2.5, walkers) * np.where(rng.random(walkers) < 0.5, 1.0, -1.0),
        walker_r=rng.uniform(0.2, 0.3, walkers),
        shapes=_shapes(cars, rng),
    )

"""What stands along one street of a route's town: the placing of primitives in a street's own
frame (along the centre line, out to one side), and the furniture of each kind of street
(kerbs, parked cars, lamps, trees, property lines, gardens, houses, side streets, clutter)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.synth.town import CURB

__all__ = ["STEP", "Rows", "Street", "furnish"]

F64 = npt.NDArray[np.float64]
STEP = 1.0  # centre-line sample spacing, m


@dataclass(frozen=True)
class Street:
    """A stretch of centre line with one character: samples ``lo`` to ``hi``."""

    lo: int
    hi: int
    kind: str
    half_width: float  # centre line to kerb, m
    sidewalk: float


class Rows:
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

    def point(self, at: int, side: float, u: float, v: float) -> F64:
        """The plan point ``u`` along and ``v`` out from sample ``at``, on ``side``."""
        p, t, out, _ = self.frame(at, side)
        c: F64 = p + t * u + out * v
        return c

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
        c = self.point(at, side, u, v)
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
        c = self.point(at, side, u, v)
        self.ellipsoids.append((c[0], c[1], z0, z1, refl, r, porosity))
        self.ell_kind.append(kind)

    def slot(self, at: int, side: float, v: float) -> None:
        p, _, out, yaw = self.frame(at, side)
        c = p + out * v
        self.slots.append((float(c[0]), float(c[1]), yaw))


def furnish(
    rows: Rows, street: Street, side: float, rng: np.random.Generator, groups: list[int]
) -> None:
    """One side of one street."""
    w, walk = street.half_width, street.sidewalk
    kerb = w
    line = kerb + walk  # the property line
    lo, hi = street.lo, street.hi
    length = (hi - lo) * STEP

    def at(u: float) -> int:
        return int(np.clip(lo + round(u / STEP), lo, hi - 1))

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


def _side_street(rows: Rows, at: int, side: float, line: float, width: float, kind: str,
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


def _tree(rows: Rows, at: int, side: float, v: float, rng: np.random.Generator,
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
    rows: Rows,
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
    rows: Rows,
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

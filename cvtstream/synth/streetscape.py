"""What a realistic town adds to the classic one's boxes: irregular facades, front gardens and
road works.

Real streets are not lined with clean boxes: fronts carry bays and balconies, upper storeys are
set back or rise above their neighbours, front gardens have hedges and bushes, and road works
fence off a parking strip or a sidewalk for a few days. These are the structures that make two
scans of one street differ in detail and that a descriptor must see past.

The facades and the vegetation are generated once per town (:func:`generate_streetscape`); a
rebuilt or torn-down building loses its own. Construction sites are drawn per session, so they
come and go between days (:meth:`Streetscape.scene`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.synth.scene import Cylinders, Ellipsoids, Prisms, Scene, ellipsoids, prisms
from cvtstream.synth.town import CURB, LANE_WIDTH, ROAD_HALF_WIDTH, SIDEWALK, Town

__all__ = ["Streetscape", "generate_streetscape"]

F64 = npt.NDArray[np.float64]
_FLOOR = 3.0  # storey height
_PARKED = 0.8  # share of the parking taken: real residential streets are full


@dataclass(frozen=True)
class Streetscape:
    """Extras of one town: facade prisms (``facade_group``: the building each belongs to) and
    vegetation (hedges and bushes, porous ellipsoids)."""

    town: Town
    facades: Prisms
    facade_group: npt.NDArray[np.int64]
    vegetation: Ellipsoids

    def construction(self, session: int) -> tuple[Prisms, F64]:
        """That day's construction sites: their prisms, and the plan rectangles they fence off
        ([K, 4]: x0, y0, x1, y1), in which no car parks."""
        return _construction(self.town, np.random.default_rng([self.town.seed, 9, session]))

    def scene(self, session: int) -> Scene:
        """The town as session ``session`` finds it, with its facades, gardens and road works."""
        town = self.town
        gone, scale = town.building_changes(session)
        keep = ~(gone | (scale != 1.0))[self.facade_group]
        sites, zones = self.construction(session)
        cars = town.parked_cars(session, share=_PARKED)
        if len(zones):
            inside = (
                (cars.cx[:, None] > zones[None, :, 0])
                & (cars.cx[:, None] < zones[None, :, 2])
                & (cars.cy[:, None] > zones[None, :, 1])
                & (cars.cy[:, None] < zones[None, :, 3])
            ).any(axis=1)
            cars = cars.take(np.flatnonzero(~inside))
        trunks, crowns = town.trees_in(session)
        return Scene(
            prisms=Prisms.concat(
                [
                    town.fixed.prisms,
                    town.buildings_in(session),
                    self.facades.take(np.flatnonzero(keep)),
                    cars,
                    sites,
                ]
            ),
            cylinders=Cylinders.concat([town.fixed.cylinders, trunks]),
            ellipsoids=Ellipsoids.concat([crowns, self.vegetation]),
            ground_reflectivity=town.fixed.ground_reflectivity,
        )


@dataclass(frozen=True)
class _Front:
    """Adds prisms in a building front's frame: ``u`` along it, ``v`` out towards the street."""

    front: F64
    along: F64
    out: F64
    yaw: float
    group: int
    rows: list[tuple[float, ...]]
    owner: list[int]

    def add(self, u: float, v: float, z0: float, z1: float, hx: float, hy: float, r: float) -> None:
        p = self.front + self.along * u + self.out * v
        self.rows.append((float(p[0]), float(p[1]), z0, z1, r, hx, hy, self.yaw))
        self.owner.append(self.group)


def _put(rows: list[tuple[float, ...]], along_x: bool, u: float, v: float, z0: float,
         z1: float, hu: float, hv: float, r: float) -> None:  # fmt: skip
    """A prism ``2 hu`` along the street (coordinate ``u``) by ``2 hv`` across it (``v``)."""
    if along_x:
        rows.append((u, v, z0, z1, r, hu, hv, 0.0))
    else:
        rows.append((v, u, z0, z1, r, hu, hv, math.pi / 2))


def _off_road(town: Town, x: F64, y: F64) -> F64:
    """Distance of points from the nearest street centre line."""
    dx = np.abs(x[:, None] - town.grid.xs[None, :]).min(axis=1)
    dy = np.abs(y[:, None] - town.grid.ys[None, :]).min(axis=1)
    out: F64 = np.minimum(dx, dy)
    return out


def generate_streetscape(town: Town) -> Streetscape:
    """Facades and front gardens for every building of ``town`` (deterministic in its seed)."""
    rng = np.random.default_rng([town.seed, 8])
    b, group = town.buildings, town.building_group
    _, first = np.unique(group, return_index=True)  # the main prism of each building
    front_x = b.cx[first] + b.hy[first] * np.sin(b.yaw[first])
    front_y = b.cy[first] - b.hy[first] * np.cos(b.yaw[first])
    garden = _off_road(town, front_x, front_y) - ROAD_HALF_WIDTH - SIDEWALK
    rows: list[tuple[float, ...]] = []
    owner: list[int] = []
    bushes: list[tuple[float, ...]] = []
    for k, i in enumerate(first.tolist()):
        g = int(group[i])
        c, s = math.cos(b.yaw[i]), math.sin(b.yaw[i])
        along, out = np.array([c, s]), np.array([s, -c])  # along the front, towards the street
        front = np.array([front_x[k], front_y[k]])
        half, top, refl = float(b.hx[i]), float(b.zmax[i]), float(b.reflectivity[i])
        floors = int((top - CURB) // _FLOOR)
        yaw = float(b.yaw[i])

        add = _Front(front, along, out, yaw, g, rows, owner).add
        if rng.random() < 0.45 and floors >= 2:  # a stepped roofline: part of it higher
            width = half * rng.uniform(0.3, 0.8)
            u = rng.uniform(-half + width, half - width)
            inset = rng.uniform(0.0, 3.0)  # the upper storeys set back from the front
            depth = float(b.hy[i]) - inset / 2
            add(u, -inset - depth, top, top + rng.uniform(2.5, 8.0), width, depth, refl)
        if rng.random() < 0.35 and floors >= 3:  # bays (oriels) from the first floor up
            depth = rng.uniform(0.5, 1.2)
            width = rng.uniform(1.2, 2.2)
            spacing = rng.uniform(6.0, 11.0)
            z1 = top - rng.uniform(0.0, _FLOOR)
            for u in np.arange(-half + spacing / 2, half - width, spacing):
                add(float(u), depth / 2, CURB + _FLOOR, z1, width, depth / 2, refl * 0.9)
        if rng.random() < 0.35 and floors >= 2:  # balconies, a continuous band per floor
            depth = rng.uniform(1.0, 1.6)
            width = half * rng.uniform(0.5, 0.95)
            u = rng.uniform(-half + width, half - width)
            for f in range(1, floors):
                z = CURB + f * _FLOOR
                add(u, depth / 2, z, z + 1.05, width, depth / 2, rng.uniform(0.15, 0.6))
        if rng.random() < 0.15:  # a shop canopy over the sidewalk's inner edge
            width = half * rng.uniform(0.4, 0.9)
            z = CURB + rng.uniform(2.6, 3.4)
            add(rng.uniform(-half + width, half - width), 0.9, z, z + 0.4, width, 0.9, 0.4)
        room = float(garden[k])
        if room > 1.4 and rng.random() < 0.6:  # a front garden: a hedge behind the sidewalk
            r = min(rng.uniform(0.45, 0.8), room / 2)
            hedge_h = rng.uniform(0.8, 1.8)
            at = front + out * (room - r - 0.1)
            for u in np.arange(-half + r, half - r, 1.3 * r):
                if rng.random() < 0.9:
                    p = at + along * (u + rng.uniform(-0.1, 0.1))
                    bushes.append((p[0], p[1], CURB, CURB + hedge_h * rng.uniform(0.9, 1.1),
                                   0.4, r, rng.uniform(0.15, 0.35)))  # fmt: skip
        if room > 2.5:  # bushes in the garden
            for _ in range(int(rng.integers(0, 4))):
                r = rng.uniform(0.5, min(1.6, room / 2))
                p = front + along * rng.uniform(-half, half) + out * rng.uniform(r, room - r)
                bushes.append((p[0], p[1], CURB, CURB + rng.uniform(0.9, 2.6), 0.38, r,
                               rng.uniform(0.2, 0.45)))  # fmt: skip
    return Streetscape(
        town=town,
        facades=prisms(rows),
        facade_group=np.asarray(owner, dtype=np.int64),
        vegetation=ellipsoids(bushes),
    )


def _construction(town: Town, rng: np.random.Generator) -> tuple[Prisms, F64]:
    """Sites on about one curb in twelve: a fenced strip of parking lane (or of parking lane
    and sidewalk), with barriers, a skip or a container inside."""
    grid = town.grid
    rows: list[tuple[float, ...]] = []
    zones: list[tuple[float, float, float, float]] = []
    inner = 2 * LANE_WIDTH + 0.1  # the site's edge towards the traffic
    for along_x, lines, cross in ((True, grid.ys, grid.xs), (False, grid.xs, grid.ys)):
        for line, (a, b) in itertools.product(lines.tolist(), itertools.pairwise(cross.tolist())):
            for side in (-1.0, 1.0):
                if rng.random() >= 0.085:
                    continue
                lo, hi = a + ROAD_HALF_WIDTH + 4.0, b - ROAD_HALF_WIDTH - 4.0
                length = min(rng.uniform(12.0, 35.0), hi - lo)
                start = rng.uniform(lo, hi - length)
                wide = rng.random() < 0.4  # the sidewalk too
                outer = ROAD_HALF_WIDTH + (SIDEWALK - 0.6 if wide else 0.0)
                mid_u = start + length / 2
                mid_v = line + side * (inner + outer) / 2

                height = rng.uniform(1.0, 2.1)  # barriers or a site fence
                refl = rng.uniform(0.3, 0.8)
                _put(rows, along_x, mid_u, line + side * inner, 0.0, height, length / 2, 0.08, refl)
                for end in (start, start + length):
                    _put(rows, along_x, end, mid_v, 0.0, height, 0.08, (outer - inner) / 2, refl)
                if wide and rng.random() < 0.6:  # a site container
                    u = start + rng.uniform(3.5, max(3.6, length - 3.5))
                    _put(
                        rows,
                        along_x,
                        u,
                        mid_v,
                        0.0,
                        rng.uniform(2.5, 2.9),
                        3.0,
                        1.2,
                        rng.uniform(0.2, 0.6),
                    )
                elif rng.random() < 0.6:  # a skip or a pile of material
                    u = start + rng.uniform(2.0, max(2.1, length - 2.0))
                    _put(
                        rows,
                        along_x,
                        u,
                        mid_v,
                        0.0,
                        rng.uniform(0.8, 1.6),
                        1.8,
                        0.8,
                        rng.uniform(0.15, 0.5),
                    )
                v0, v1 = sorted((line + side * inner, line + side * outer))
                zones.append((start, v0, start + length, v1) if along_x
                             else (v0, start, v1, start + length))  # fmt: skip
    return prisms(rows), np.asarray(zones, dtype=np.float64).reshape(-1, 4)

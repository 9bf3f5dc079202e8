"""A procedural town: a street grid with curbs, buildings, poles, trees and parked cars.

The town is generated once per fleet seed; each session then sees it as it stood on its own
day (:meth:`Town.scene`): parked cars come and go, crowns grow or are cut back, a few trees are
felled and a few buildings are rebuilt higher or lower or torn down. Session 0 sees the town as
generated.

Layout, in metres: streets run along x and y at irregular spacing; a road is ``2 *
ROAD_HALF_WIDTH`` wide (per direction: a parking strip at the curb and two lanes), the block
between roads is a slab ``CURB`` high (its edge is the curb), with a sidewalk of ``SIDEWALK``
before the building line.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.synth.scene import Cylinders, Ellipsoids, Prisms, Scene, cylinders, prisms

__all__ = ["LANE_WIDTH", "ROAD_HALF_WIDTH", "StreetGrid", "Town", "generate_town"]

F64 = npt.NDArray[np.float64]

LANE_WIDTH = 2.9
PARKING_WIDTH = 2.2
ROAD_HALF_WIDTH = PARKING_WIDTH + 2 * LANE_WIDTH  # 8.0
SIDEWALK = 3.0
CURB = 0.15
_SLOT = 6.5  # parking slot length


@dataclass(frozen=True)
class StreetGrid:
    """Street centre lines: ``xs`` for the streets running along y, ``ys`` for those along x.

    Intersection (i, j) is at (xs[i], ys[j]). Routes use the inner intersections only, so every
    street driven has blocks (and buildings) on both sides.
    """

    xs: F64
    ys: F64

    def point(self, node: tuple[int, int]) -> tuple[float, float]:
        return float(self.xs[node[0]]), float(self.ys[node[1]])

    def inside(self, node: tuple[int, int]) -> bool:
        i, j = node
        return 1 <= i <= len(self.xs) - 2 and 1 <= j <= len(self.ys) - 2

    @staticmethod
    def lane_offset(lane: int) -> float:
        """Distance right of the centre line of lane ``lane`` (0 = inner lane, 1 = outer)."""
        return (lane + 0.5) * LANE_WIDTH


@dataclass(frozen=True)
class Town:
    """Everything generated for a seed; :meth:`scene` gives one session's view of it."""

    seed: int
    grid: StreetGrid
    fixed: Scene  # curbs and sidewalks, poles: never change
    buildings: Prisms
    building_group: npt.NDArray[np.int64]  # prisms of one building share a group
    trunks: Cylinders
    crowns: Ellipsoids  # crowns[k] sits on trunks[k]
    slots: F64  # parking slots [K, 3]: x, y, yaw
    terrain: F64  # road unevenness [K, 4]: slope amplitude, wave vector x, y, phase

    def terrain_slope(self, x: npt.ArrayLike, y: npt.ArrayLike) -> tuple[F64, F64]:
        """Gradient of the road surface at (x, y): a few gentle waves, slopes under 2 %.

        The geometry stays flat; the gradient only tilts the vehicle (and so its sensor), the
        way uneven roads tilt real ones.
        """
        return terrain_gradient(self.terrain, x, y)

    def _rng(self, session: int, what: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 7, session, what])

    def parked_cars(self, session: int, share: float = 0.55) -> Prisms:
        """The cars parked on session ``session``'s day: about ``share`` of the slots taken
        (the classic world: half)."""
        return _parked_cars(self.slots, self._rng(session, 0), share)

    def buildings_in(self, session: int) -> Prisms:
        """The buildings as they stand on that day (session 0: as generated)."""
        if session == 0:
            return self.buildings
        return _rebuild(self.buildings, self.building_group, self._rng(session, 1))

    def building_changes(self, session: int) -> tuple[npt.NDArray[np.bool_], F64]:
        """Per building group on that day: torn down, and the height scale of the rest (1 =
        as generated), as :meth:`buildings_in` applies them."""
        groups = int(self.building_group.max()) + 1 if len(self.building_group) else 0
        if session == 0:
            return np.zeros(groups, dtype=np.bool_), np.ones(groups)
        return _changes(groups, self._rng(session, 1))

    def trees_in(self, session: int) -> tuple[Cylinders, Ellipsoids]:
        """Trunks and crowns on that day (session 0: as generated)."""
        if session == 0:
            return self.trunks, self.crowns
        return _seasons(self.trunks, self.crowns, self._rng(session, 2))

    def scene(self, session: int) -> Scene:
        """The town as session ``session`` finds it (deterministic in seed and session)."""
        trunks, crowns = self.trees_in(session)
        return Scene(
            prisms=Prisms.concat(
                [self.fixed.prisms, self.buildings_in(session), self.parked_cars(session)]
            ),
            cylinders=Cylinders.concat([self.fixed.cylinders, trunks]),
            ellipsoids=crowns,
            ground_reflectivity=self.fixed.ground_reflectivity,
        )


def _sides(x0: float, y0: float, x1: float, y1: float) -> list[tuple[F64, F64, float]]:
    """The four curb lines of a block: (start corner, along unit, length), inward on the left."""
    return [
        (np.array([x0, y0]), np.array([1.0, 0.0]), x1 - x0),
        (np.array([x1, y0]), np.array([0.0, 1.0]), y1 - y0),
        (np.array([x1, y1]), np.array([-1.0, 0.0]), x1 - x0),
        (np.array([x0, y1]), np.array([0.0, -1.0]), y1 - y0),
    ]


def _left(a: F64) -> F64:
    return np.array([-a[1], a[0]])


def _block(
    rng: np.random.Generator,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
    buildings: list[tuple[float, ...]],
    groups: list[int],
    fixed: list[tuple[float, ...]],
    poles: list[tuple[float, ...]],
    trees: list[tuple[float, ...]],
) -> None:
    """Fill one block: its slab, and along each curb buildings, fences, poles and trees."""
    fixed.append(((x0 + x1) / 2, (y0 + y1) / 2, 0.0, CURB, 0.25, (x1 - x0) / 2, (y1 - y0) / 2, 0.0))
    district = rng.uniform(7.0, 24.0)  # typical building height of this block
    for start, along, length in _sides(x0, y0, x1, y1):
        inward = _left(along)
        yaw = math.atan2(along[1], along[0])
        depth_room = ((y1 - y0) if along[1] == 0 else (x1 - x0)) / 2 - SIDEWALK - 1.0
        t = SIDEWALK + rng.uniform(0.0, 4.0)  # the cross street's sidewalk comes first
        end = length - SIDEWALK
        while t < end - 6.0:
            if rng.random() < 0.15:  # a vacant lot or a car park
                t += rng.uniform(10.0, 25.0)
                continue
            front = min(rng.uniform(10.0, 30.0), end - t)
            depth = rng.uniform(10.0, max(10.5, min(28.0, depth_room)))
            setback = rng.uniform(0.3, 4.0)
            height = float(np.clip(district * rng.uniform(0.6, 1.4), 3.5, 45.0))
            refl = rng.uniform(0.2, 0.6)
            turn = math.radians(rng.uniform(-12.0, 12.0)) if rng.random() < 0.08 else 0.0
            shrink = 0.85 if turn else 1.0
            c = start + along * (t + front / 2) + inward * (SIDEWALK + setback + depth / 2)
            group = groups[-1] + 1 if groups else 0
            buildings.append(
                (c[0], c[1], CURB, CURB + height, refl, shrink * front / 2, shrink * depth / 2,
                 yaw + turn)
            )  # fmt: skip
            groups.append(group)
            if rng.random() < 0.2:  # an L-shaped building: a wing behind one end
                wing = front * rng.uniform(0.3, 0.5)
                extra = rng.uniform(5.0, 12.0)
                wing_at = t + (wing / 2 if rng.random() < 0.5 else front - wing / 2)
                cw = start + along * wing_at + inward * (SIDEWALK + setback + depth + extra / 2)
                buildings.append(
                    (cw[0], cw[1], CURB, CURB + height * rng.uniform(0.6, 1.0), refl,
                     wing / 2, extra / 2 + 0.5, yaw)
                )  # fmt: skip
                groups.append(group)
            if setback > 2.0 and rng.random() < 0.3:  # a front fence or wall
                cf = start + along * (t + front / 2) + inward * (SIDEWALK + 0.2)
                fixed.append(
                    (cf[0], cf[1], CURB, CURB + rng.uniform(0.8, 1.6), 0.3, front / 2, 0.1, yaw)
                )
            t += front + (rng.uniform(0.0, 5.0) if rng.random() < 0.7 else 0.0)
        for t in np.arange(rng.uniform(4.0, 12.0), length - 3.0, rng.uniform(25.0, 40.0)):
            p = start + along * t + inward * 0.5
            poles.append((p[0], p[1], 0.0, rng.uniform(6.0, 9.0), 0.5, 0.1))
        if rng.random() < 0.6:  # a tree-lined side
            for t in np.arange(rng.uniform(3.0, 8.0), length - 3.0, rng.uniform(7.0, 13.0)):
                p = start + along * (t + rng.uniform(-0.5, 0.5)) + inward * 1.6
                trunk_h = rng.uniform(1.8, 3.2)
                rz = rng.uniform(1.4, 3.0)
                trees.append(
                    (p[0], p[1], trunk_h, rng.uniform(0.12, 0.25), rng.uniform(1.5, 3.2), rz,
                     rng.uniform(0.2, 0.45))
                )  # fmt: skip


def _street_slots(grid: StreetGrid, rng: np.random.Generator) -> F64:
    """Parking slots along both curbs of every street segment, clear of intersections."""
    out: list[tuple[float, float, float]] = []
    lateral = ROAD_HALF_WIDTH - PARKING_WIDTH / 2
    for along_x, lines, cross in ((True, grid.ys, grid.xs), (False, grid.xs, grid.ys)):
        for c in lines:
            for a, b in itertools.pairwise(cross.tolist()):
                lo, hi = a + ROAD_HALF_WIDTH + 5.0, b - ROAD_HALF_WIDTH - 5.0
                for s in np.arange(lo + rng.uniform(0, 2), hi - _SLOT, _SLOT):
                    m = s + _SLOT / 2
                    for side in (-1.0, 1.0):
                        if along_x:
                            out.append((m, c + side * lateral, 0.0))
                        else:
                            out.append((c + side * lateral, m, math.pi / 2))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def _parked_cars(slots: F64, rng: np.random.Generator, share: float = 0.55) -> Prisms:
    """Cars in about ``share`` of the slots, each its own size and colour: a body and a cabin,
    or a van."""
    taken = slots[rng.random(len(slots)) < share]
    n = len(taken)
    if n == 0:
        return prisms([])
    yaw = (
        taken[:, 2] + np.radians(rng.normal(0.0, 2.0, n)) + np.where(rng.random(n) < 0.5, 0, np.pi)
    )
    shift = rng.uniform(-0.6, 0.6, n)
    cx = taken[:, 0] + shift * np.cos(taken[:, 2])
    cy = taken[:, 1] + shift * np.sin(taken[:, 2])
    van = rng.random(n) < 0.15
    length = np.where(van, rng.uniform(5.0, 6.0, n), rng.uniform(3.8, 5.0, n))
    width = np.where(van, rng.uniform(1.9, 2.1, n), rng.uniform(1.7, 1.95, n))
    top = np.where(van, rng.uniform(2.0, 2.6, n), rng.uniform(0.85, 1.05, n))
    refl = rng.uniform(0.1, 0.8, n)
    body = Prisms(cx, cy, np.full(n, 0.25), top, refl, length / 2, width / 2, yaw)
    car = ~van
    cab_len = length[car] * rng.uniform(0.45, 0.6, int(car.sum()))
    back = (length[car] - cab_len) / 2 * rng.uniform(0.0, 0.6, int(car.sum()))
    cab = Prisms(
        cx[car] - back * np.cos(yaw[car]),
        cy[car] - back * np.sin(yaw[car]),
        top[car],
        top[car] + rng.uniform(0.45, 0.6, int(car.sum())),
        refl[car] * 0.6,
        cab_len / 2,
        width[car] / 2 - 0.08,
        yaw[car],
    )
    return Prisms.concat([body, cab])


def _changes(groups: int, rng: np.random.Generator) -> tuple[npt.NDArray[np.bool_], F64]:
    """Per building group: torn down, and the height scale of the rest (1 = unchanged)."""
    changed = rng.random(groups) < 0.03
    gone = changed & (rng.random(groups) < 0.35)
    return gone, np.where(changed & ~gone, rng.uniform(0.5, 1.6, groups), 1.0)


def _rebuild(buildings: Prisms, group: npt.NDArray[np.int64], rng: np.random.Generator) -> Prisms:
    """About 3 % of buildings changed: a third torn down, the rest rebuilt higher or lower."""
    groups = int(group.max()) + 1 if len(group) else 0
    gone, scales = _changes(groups, rng)
    scale = scales[group]
    zmax = buildings.zmin + (buildings.zmax - buildings.zmin) * scale
    moved = Prisms(
        buildings.cx,
        buildings.cy,
        buildings.zmin,
        zmax,
        buildings.reflectivity,
        buildings.hx,
        buildings.hy,
        buildings.yaw,
    )
    return moved.take(np.flatnonzero(~gone[group]))


def _seasons(
    trunks: Cylinders, crowns: Ellipsoids, rng: np.random.Generator
) -> tuple[Cylinders, Ellipsoids]:
    """Crowns grown or cut back (radius x 0.8-1.2, foliage denser or sparser); 4 % felled."""
    n = len(crowns)
    scale = rng.uniform(0.8, 1.2, n)
    zmin = crowns.zmin
    grown = Ellipsoids(
        crowns.cx,
        crowns.cy,
        zmin,
        zmin + (crowns.zmax - zmin) * scale,
        crowns.reflectivity,
        crowns.r * scale,
        np.clip(crowns.porosity + rng.normal(0.0, 0.08, n), 0.1, 0.7),
    )
    keep = np.flatnonzero(rng.random(n) >= 0.04)
    return trunks.take(keep), grown.take(keep)


def generate_town(seed: int, blocks_x: int, blocks_y: int) -> Town:
    """A town of ``blocks_x`` x ``blocks_y`` blocks (at least 3 x 3: routes stay inside)."""
    rng = np.random.default_rng([seed, 1])
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(80.0, 140.0, blocks_x))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(80.0, 140.0, blocks_y))])
    grid = StreetGrid(xs - xs[-1] / 2, ys - ys[-1] / 2)
    buildings: list[tuple[float, ...]] = []
    groups: list[int] = []
    fixed: list[tuple[float, ...]] = []
    poles: list[tuple[float, ...]] = []
    trees: list[tuple[float, ...]] = []
    for i in range(blocks_x):
        for j in range(blocks_y):
            _block(
                rng,
                grid.xs[i] + ROAD_HALF_WIDTH,
                grid.ys[j] + ROAD_HALF_WIDTH,
                grid.xs[i + 1] - ROAD_HALF_WIDTH,
                grid.ys[j + 1] - ROAD_HALF_WIDTH,
                buildings,
                groups,
                fixed,
                poles,
                trees,
            )
    tree = np.asarray(trees, dtype=np.float64).reshape(-1, 7)
    x, y, trunk_h, trunk_r, crown_r, crown_rz, porosity = tree.T
    crown_lo = trunk_h - 0.4
    return Town(
        seed=seed,
        grid=grid,
        fixed=Scene(prisms(fixed), cylinders(poles), Ellipsoids.concat([])),
        buildings=prisms(buildings),
        building_group=np.asarray(groups, dtype=np.int64),
        trunks=Cylinders(x, y, np.zeros_like(x), trunk_h, np.full_like(x, 0.3), trunk_r),
        crowns=Ellipsoids(
            x, y, crown_lo, crown_lo + 2 * crown_rz, np.full_like(x, 0.35), crown_r, porosity
        ),
        slots=_street_slots(grid, rng),
        terrain=_terrain(rng),
    )


def terrain_gradient(terrain: F64, x: npt.ArrayLike, y: npt.ArrayLike) -> tuple[F64, F64]:
    """Gradient at (x, y) of a surface of waves ``terrain`` [K, 4] (amplitude, wave vector x,
    y, phase)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    gx, gy = np.zeros_like(x), np.zeros_like(y)
    for amp, kx, ky, phase in terrain:
        k = math.hypot(kx, ky)
        c = amp * np.cos(kx * x + ky * y + phase) / k
        gx, gy = gx + c * kx, gy + c * ky
    return gx, gy


def _terrain(rng: np.random.Generator, waves: int = 4) -> F64:
    wavelength = rng.uniform(40.0, 250.0, waves)
    angle = rng.uniform(0.0, 2.0 * math.pi, waves)
    k = 2.0 * math.pi / wavelength
    return np.stack(
        [
            rng.uniform(0.002, 0.005, waves),
            k * np.cos(angle),
            k * np.sin(angle),
            rng.uniform(0.0, 2.0 * math.pi, waves),
        ],
        axis=1,
    )

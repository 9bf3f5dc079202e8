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
small clutter and moving traffic (:mod:`~cvtstream.synth.route_traffic`); the ``classic`` one
keeps buildings, parked cars, poles and trees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from cvtstream.synth.route import Route
from cvtstream.synth.scene import Cylinders, Ellipsoids, Prisms, Scene, cylinders, ellipsoids
from cvtstream.synth.street_furniture import STEP, Rows, Street, furnish
from cvtstream.synth.town import (
    LANE_WIDTH,
    _parked_cars,
    _rebuild,
    _seasons,
    _terrain,
    terrain_gradient,
)

__all__ = ["STEP", "Corridor", "generate_corridor"]  # STEP: the centre line's spacing

F64 = npt.NDArray[np.float64]
_SAME_STREET = 6.0  # a sample this close to an earlier pass's is that street again
_KINDS = ("residential", "urban", "open")
_CLEARANCE = 4.5  # m: the lowest a crown may hang over the road
_TRACK_CLEAR = 1.3  # m: nothing lower than the car's roof this close to the track
_PARKED = 0.8  # share of a street's parking taken on a given day (residential streets are full)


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


def _centre_line(route: Route) -> tuple[F64, F64]:
    """Samples every metre along the route, shifted half a lane left, and their tangents."""
    arc = route.arc
    s = np.arange(0.0, arc[-1], STEP)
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
        new[i] = not any(j < i - 3 * _SAME_STREET / STEP for j in near)
    return new


def _streets(new: npt.NDArray[np.bool_], rng: np.random.Generator) -> list[Street]:
    """The first-pass samples cut into streets of 40-160 m, each with its own character."""
    out: list[Street] = []
    idx = np.flatnonzero(new)
    if len(idx) == 0:
        return out
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    for run in runs:
        lo, end = int(run[0]), int(run[-1]) + 1
        while lo < end:
            hi = min(end, lo + int(rng.uniform(40.0, 160.0) / STEP))
            kind = str(rng.choice(_KINDS, p=[0.55, 0.25, 0.2]))
            half = {"urban": rng.uniform(4.5, 7.0), "residential": rng.uniform(3.8, 5.5),
                    "open": rng.uniform(3.5, 5.0)}[kind]  # fmt: skip
            out.append(Street(lo, hi, kind, float(half), float(rng.uniform(1.5, 3.0))))
            lo = hi
    return out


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
    rows = Rows(centre, tangent)
    groups: list[int] = []
    for street in streets:
        half[street.lo : street.hi] = street.half_width
        for side in (1.0, -1.0):
            furnish(rows, street, side, rng, groups)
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

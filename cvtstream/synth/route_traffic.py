"""Moving traffic on a real route's streets: vehicles in both lanes of the town's centre line
and people on its sidewalks, each at its own speed, drawn per session (the realistic world)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.synth.corridor import STEP, Corridor
from cvtstream.synth.route import RouteDrive
from cvtstream.synth.scene import Cylinders, Ellipsoids, Scene
from cvtstream.synth.town import CURB, LANE_WIDTH
from cvtstream.synth.traffic import _Shapes, _shapes

__all__ = ["CorridorTraffic", "corridor_traffic"]

F64 = npt.NDArray[np.float64]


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
        span = n * STEP
        s = np.mod(self.s0 + self.speed * t, span)
        k = np.clip((s / STEP).astype(np.int64), 0, n - 1)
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
        wk = np.clip((ws / STEP).astype(np.int64), 0, n - 1)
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
    span = len(corridor.centre) * STEP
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

"""Each recording vehicle of a realistic fleet: how its LiDAR is mounted, and its own body.

Real fleets are not one car: every vehicle carries its sensor at its own height and, however
carefully it was mounted, a little pitched and rolled; and the lowest beams of a roof-mounted
sensor end on the vehicle's own roof and bonnet, which drivers crop, so they come back as no
return. A :class:`Mount` is drawn per session (each session is a drive by another vehicle); the
same seed and session give the same mount.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cvtstream.geometry import matrix_to_quat, rotation_from_rpy, rotation_z
from cvtstream.synth.sensors import SensorModel

__all__ = ["Mount", "draw_mount"]

F64 = npt.NDArray[np.float64]

_HEIGHT_SPREAD = (-0.18, 0.32)  # around the configured height: 1.55-2.05 m for 1.73
_PITCH_DEG = 2.0
_ROLL_DEG = 1.0


@dataclass(frozen=True)
class Mount:
    """The sensor on one vehicle. ``height`` metres above the ground; ``pitch`` (nose up) and
    ``roll`` (left side up) in radians, static, relative to base_link. The vehicle's body,
    seen from the sensor (x forward, y left): a cabin roof ``roof`` metres above the ground over
    x in ``roof_x`` and |y| < ``roof_half_width``, and below it the body ``body`` metres high
    over ``body_x`` and |y| < ``body_half_width``."""

    height: float
    pitch: float
    roll: float
    roof: float
    roof_x: tuple[float, float]
    roof_half_width: float
    body: float
    body_x: tuple[float, float]
    body_half_width: float
    #: (azimuth rad, distance m) of the rig's parts that return a point: a rack, a mirror,
    #: an antenna, about a metre above the road
    rig: tuple[tuple[float, float], ...] = ()

    def rig_returns(
        self, model: SensorModel
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], F64]:
        """The few rays that come back from the vehicle itself (beam, column, range). Real
        roof-mounted sensors see such points of their own car or rack in every sweep, always
        in the same place (KITTI's HDL-64E: 4-6 pixels of its bird's-eye view, 1.2-2.1 m out,
        0.9-1.2 m above the road)."""
        d = self._base_directions(model)
        beams, cols, ranges = [], [], []
        for az, dist in self.rig:
            col = int(np.argmin(np.abs(np.angle(np.exp(1j * (model.azimuths - az))))))
            horizontal = np.hypot(d[0, :, col], d[1, :, col])
            below = self.height + dist * d[2, :, col] / np.maximum(horizontal, 1e-9)
            beam = int(np.argmin(np.abs(below - 1.05)))  # the beam reaching it at ~1 m
            beams.append(beam)
            cols.append(col)
            ranges.append(dist / float(horizontal[beam]))
        return np.array(beams, dtype=np.intp), np.array(cols, dtype=np.intp), np.array(ranges)

    def rotation(self) -> F64:
        """base_link_from_sensor rotation: roll about x, then pitch (nose up) about y."""
        return rotation_from_rpy(self.roll, -self.pitch, 0.0)  # ROS' pitch is nose down

    def quaternion(self, yaw: float = 0.0) -> dict[str, float]:
        """(x, y, z, w) of yaw about z composed with :meth:`rotation`."""
        pose = rotation_z(yaw)
        pose[:3, :3] = pose[:3, :3] @ self.rotation()
        q, _ = matrix_to_quat(pose)
        return dict(zip("xyzw", (float(v) for v in q), strict=True))

    def directions(self, model: SensorModel) -> F64:
        """[3, beams, steps] unit vectors in the sensor frame of the rays the ray caster casts
        for this mount (elevations tilted by pitch and roll, azimuths as they are: the caster's
        small-angle rule), so points laid along them land where the rays hit once the tf tree
        turns them back into base_link."""
        base = self._base_directions(model)
        out: F64 = np.einsum("ji,jbs->ibs", self.rotation(), base)
        return out

    def _base_directions(self, model: SensorModel) -> F64:
        az = model.azimuths[None, :]
        elev = np.radians(model.elevations_deg)[:, None] + (
            self.pitch * np.cos(az) + self.roll * np.sin(az)
        )
        return np.stack(
            [np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)]
        ).astype(np.float64)

    def blocked(self, model: SensorModel) -> npt.NDArray[np.bool_]:
        """[beams, steps]: rays that end on the vehicle's own roof or body (no return)."""
        d = self._base_directions(model)
        down = d[2] < -1e-6
        out = np.zeros(d.shape[1:], dtype=np.bool_)
        for top, (x0, x1), half in (
            (self.roof, self.roof_x, self.roof_half_width),
            (self.body, self.body_x, self.body_half_width),
        ):
            drop = self.height - top
            if drop <= 0:
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(down, drop / -d[2], 0.0)
            x, y = t * d[0], t * d[1]
            out |= down & (x > x0) & (x < x1) & (np.abs(y) < half)
        return out


def draw_mount(seed: int, session: int, height: float) -> Mount:
    """The mount of session ``session``'s vehicle: height ``height`` - 0.18 to + 0.32 m,
    pitch within +-2 and roll within +-1 degrees, on a car or van whose roof sits 0.15 to
    0.45 m below the sensor."""
    rng = np.random.default_rng([seed, 12, session])
    h = float(height + rng.uniform(*_HEIGHT_SPREAD))
    pitch = math.radians(float(rng.uniform(-_PITCH_DEG, _PITCH_DEG)))
    roll = math.radians(float(rng.uniform(-_ROLL_DEG, _ROLL_DEG)))
    roof = float(min(rng.uniform(1.42, 1.62), h - 0.15))
    if h - roof > 0.45:  # a mast or a rack: the roof stays where cars have it
        roof = max(roof, h - rng.uniform(0.3, 0.45))
    length = float(rng.uniform(4.3, 4.9))
    ahead = float(rng.uniform(-0.6, 0.2))  # sensor position ahead of the car's centre
    roof_len = float(rng.uniform(1.6, 2.3))
    parts = int(rng.integers(6, 10))
    rig_az, rig_dist = rng.uniform(-math.pi, math.pi, parts), rng.uniform(1.2, 2.0, parts)
    return Mount(
        height=h,
        pitch=pitch,
        roll=roll,
        roof=roof,
        roof_x=(-roof_len / 2 - ahead, roof_len / 2 - ahead),
        roof_half_width=float(rng.uniform(0.6, 0.75)),
        body=float(rng.uniform(0.95, 1.1)),
        body_x=(-length / 2 - ahead, length / 2 - ahead),
        body_half_width=float(rng.uniform(0.85, 0.95)),
        rig=tuple(zip(rig_az.tolist(), rig_dist.tolist(), strict=True)),
    )

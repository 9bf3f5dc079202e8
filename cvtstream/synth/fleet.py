"""Write a simulated fleet: one ROS 2 MCAP log per session, as a vehicle's recorder writes it.

Each log holds, in log-time order (zstd chunks, with summary and indexes):

========================  ======  =====================================================
topic                     rate    content
========================  ======  =====================================================
sensor topic              10 Hz   sensor_msgs/PointCloud2 in the driver's layout, stamped
                                  at the start of the sweep, logged when it is complete
``/tf_static``            once    base_link -> sensor frame (and -> gnss)
``/tf``                   50 Hz   odom -> base_link (the odometry)
``/tf``                   10 Hz   map -> odom (a localiser's correction: map -> base_link
                                  is the ground truth at each sweep stamp)
``/odom``                 50 Hz   nav_msgs/Odometry, drifting like wheel odometry
``/ground_truth/pose``    10 Hz   geometry_msgs/PoseStamped: the sensor's pose in map
                                  (heading and mount: see below)
``/gnss/fix``             10 Hz   sensor_msgs/NavSatFix, with ``gnss=True`` only
========================  ======  =====================================================

The map frame is the town's frame (x east, y north, z up, ground at z = 0). Same config and
seed, same bytes. Memory stays bounded: a sweep is written before the next is cast.

Two worlds (``FleetConfig.world``):

* ``classic``: the town of :mod:`~cvtstream.synth.town` (parked cars, trees and buildings
  changing between days), every session with the sensor level at ``mount_height``. The
  ground-truth orientation is the heading alone.
* ``realistic``: the same town with what real drives have besides (moving traffic and people,
  :mod:`~cvtstream.synth.traffic`; irregular facades, front gardens and road works changing
  between days, :mod:`~cvtstream.synth.streetscape`), and each session recorded by another
  vehicle (:mod:`~cvtstream.synth.vehicle`): its own mount height (``mount_height`` - 0.18 to
  + 0.32 m), a static mount pitch (+-2 degrees) and roll (+-1 degree) written into
  ``/tf_static`` as a full quaternion, and its own roof and bonnet hiding the lowest beams.
  The ground-truth pose is map -> sensor exactly as the tf tree composes it: position at that
  session's mount height, orientation the heading times the mount's pitch and roll (the
  readers, :mod:`cvtstream.sources.pose_tracker`, take any rotation).

In both worlds the body's own pitch and roll on the road (slopes, braking, cornering) tilt
the beams but are in neither the tf tree nor the ground truth, as with a real vehicle whose
localiser reports a planar pose.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol, get_args

import numpy as np
from pydantic import Field, field_validator, model_validator

from cvtstream.choices import World
from cvtstream.config import Settings
from cvtstream.geometry import enu_to_geodetic, quat_from_yaw
from cvtstream.sources.session_writer import SessionWriter
from cvtstream.synth.corridor import generate_corridor
from cvtstream.synth.motion import Motion, wheel_odometry
from cvtstream.synth.raycast import cast_sweep
from cvtstream.synth.route import FrameRange, Route, parse_frames, read_route
from cvtstream.synth.route_traffic import corridor_traffic
from cvtstream.synth.routes import SessionKind, plan_sessions
from cvtstream.synth.scene import Cylinders, Ellipsoids, Prisms, Scene
from cvtstream.synth.sensors import SensorModel, sensor, sensors
from cvtstream.synth.streetscape import generate_streetscape
from cvtstream.synth.town import generate_town
from cvtstream.synth.traffic import generate_traffic
from cvtstream.synth.vehicle import Mount, draw_mount

__all__ = ["GROUND_TRUTH_TOPIC", "WORLDS", "FleetConfig", "SessionLog", "World", "write_fleet"]

_EPOCH_NS = 1_772_438_400 * 1_000_000_000  # 2026-03-02 08:00 UTC: the fleet's first day
_DAY_NS = 86_400 * 1_000_000_000
_ODOM_HZ = 50
_DATUM = (48.1374, 11.5755, 520.0)  # lat, lon, alt of the map origin
_GNSS_HEIGHT = 1.9
_RECEIPT_NS = 3_000_000  # driver + transport latency before the recorder logs a sweep
GROUND_TRUTH_TOPIC = "/ground_truth/pose"
WORLDS: tuple[str, ...] = get_args(World)


class FleetConfig(Settings):
    """What ``cvtstream synth`` writes."""

    what: ClassVar[str] = "fleet config"

    sessions: int = Field(default=3, strict=True, ge=1, le=64)
    scans_per_session: int = Field(default=100, strict=True, ge=1, le=100_000)
    sensor: str = "hdl32e"
    seed: int = Field(default=0, strict=True, ge=0)
    gnss: bool = False
    mount_height: float = Field(default=1.73, gt=0.3, le=5.0)
    blocks: int | None = Field(
        default=None, ge=3, le=40, description="town size in blocks a side (default: by route)"
    )
    world: World = Field(
        default="classic",
        description="classic: the clean town; realistic: with traffic, people, irregular "
        "facades, gardens, road works and a mount of its own per vehicle",
    )

    route: Path | None = Field(
        default=None,
        description="drive a real trajectory (a KITTI, TUM or CSV pose file) instead of a "
        "random one; the town is generated around it",
    )
    frames: tuple[str, ...] | None = Field(
        default=None,
        description="with route: each session's frames, FIRST-LAST (default: the route cut "
        "into `sessions` equal parts)",
    )

    @field_validator("frames")
    @classmethod
    def _frame_ranges(cls, ranges: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if ranges is not None:
            for text in ranges:
                parse_frames(text)
            if not ranges:
                raise ValueError("give at least one frame range")
        return ranges

    @model_validator(mode="after")
    def _frames_need_a_route(self) -> FleetConfig:
        if self.frames is not None and self.route is None:
            raise ValueError("frames are frames of a route: give route too")
        return self

    @field_validator("world", mode="before")
    @classmethod
    def _known_world(cls, name: object) -> object:
        if name not in WORLDS:
            raise ValueError(f"unknown world {name!r}; known: {', '.join(WORLDS)}")
        return name

    @field_validator("sensor")
    @classmethod
    def _known_sensor(cls, name: str) -> str:
        if name not in sensors():
            raise ValueError(f"unknown sensor {name!r}; known: {', '.join(sorted(sensors()))}")
        return name

    def sensor_model(self) -> SensorModel:
        return sensor(self.sensor)

    def session_frames(self, route: Route) -> list[FrameRange]:
        """The frame range of every session on ``route``."""
        if self.frames is None:
            return route.split(self.sessions)
        ranges = [parse_frames(text) for text in self.frames]
        for frames in ranges:
            route.check(frames)
        return ranges

    def route_scans(self, drive: Motion) -> int:
        """Sweeps of a session on a route: as many as its frames last, capped by
        ``scans_per_session`` when that is given."""
        scans = int(drive.duration * self.sensor_model().rate_hz + 1e-6) + 1
        if "scans_per_session" in self.model_fields_set:
            scans = min(scans, self.scans_per_session)
        return scans

    def total_scans(self) -> int:
        """Sweeps the whole fleet will write (reads the route, if any)."""
        if self.route is None:
            return self.sessions * self.scans_per_session
        route = read_route(self.route)
        return sum(self.route_scans(route.drive(f)) for f in self.session_frames(route))

    def town_blocks(self) -> int:
        """Blocks a side: enough that a session rarely drives a street twice."""
        if self.blocks is not None:
            return self.blocks
        route = self.scans_per_session / self.sensor_model().rate_hz * 12.0
        return int(min(12, max(4, math.ceil(math.sqrt(route / 110.0)) + 2)))


@dataclass(frozen=True)
class SessionLog:
    """One written session."""

    index: int
    kind: SessionKind
    path: Path
    scans: int
    start_ns: int
    route_m: float
    lane: int


def _quat_z(yaw: float) -> dict[str, float]:
    return dict(zip("xyzw", quat_from_yaw(yaw), strict=True))


def _merge(a: Scene, b: Scene) -> Scene:
    return Scene(
        prisms=Prisms.concat([a.prisms, b.prisms]),
        cylinders=Cylinders.concat([a.cylinders, b.cylinders]),
        ellipsoids=Ellipsoids.concat([a.ellipsoids, b.ellipsoids]),
        ground_reflectivity=a.ground_reflectivity,
    )


def _stamp(ns: int) -> dict[str, int]:
    sec, nanosec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def _transform(
    parent: str,
    child: str,
    ns: int,
    x: float,
    y: float,
    z: float,
    yaw: float,
    rotation: dict[str, float] | None = None,
) -> Any:
    """A TransformStamped; ``rotation`` (a quaternion) replaces the yaw-only one if given."""
    return {
        "header": {"stamp": _stamp(ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": {"x": x, "y": y, "z": z},
            "rotation": _quat_z(yaw) if rotation is None else rotation,
        },
    }


class _Ordered:
    """Messages go out in log-time order whatever order they are produced in."""

    def __init__(self, writer: SessionWriter) -> None:
        self.writer = writer
        self.heap: list[tuple[int, int, str, str, Any]] = []
        self.count = itertools.count()

    def put(self, log_time: int, topic: str, schema: str, msg: Any) -> None:
        heapq.heappush(self.heap, (log_time, next(self.count), topic, schema, msg))

    def flush(self, before_ns: int | None = None) -> None:
        while self.heap and (before_ns is None or self.heap[0][0] < before_ns):
            log_time, _, topic, schema, msg = heapq.heappop(self.heap)
            if schema == "cloud":
                stamp, points = msg
                self.writer.write_scan(stamp, points, log_time_ns=log_time)
            else:
                self.writer.write_message(topic, schema, msg, log_time)


class _Traffic(Protocol):
    def at(self, t: float, reach: float) -> Scene: ...


@dataclass(frozen=True)
class _Session:
    """What writing one session needs, whichever town and route it comes from: the drive, the
    town as that day finds it, its traffic (realistic world) and the road's slope."""

    index: int
    drive: Motion
    scene: Scene
    traffic: _Traffic | None
    slope: Callable[[Any, Any], tuple[Any, Any]]
    scans: int


def _write_session(
    path: Path,
    plan: _Session,
    config: FleetConfig,
    start_ns: int,
    progress: Callable[[int], None] | None,
) -> int:
    model = config.sensor_model()
    mount: Mount | None = None
    scene, traffic = plan.scene, plan.traffic
    if config.world == "classic":
        height = config.mount_height
    else:
        mount = draw_mount(config.seed, plan.index, config.mount_height)
        height = mount.height
        directions = mount.directions(model)
        own_body = mount.blocked(model)
        rig_beam, rig_col, rig_range = mount.rig_returns(model)
    rng = np.random.default_rng([config.seed, 4, plan.index])
    sweep_s = 1.0 / model.rate_hz
    scans = plan.scans
    duration = scans * sweep_s
    n_odom = round(duration * _ODOM_HZ) + _ODOM_HZ // 10 + 1
    t_odom = np.arange(n_odom, dtype=np.float64) / _ODOM_HZ
    gx, gy, gyaw = plan.drive.pose(t_odom)
    odom = wheel_odometry(t_odom, gx, gy, gyaw, rng)
    per_sweep = round(_ODOM_HZ * sweep_s)
    col_t = np.arange(model.azimuth_steps, dtype=np.float64) / (model.azimuth_steps * model.rate_hz)
    fix_bias = np.zeros(2)

    with SessionWriter(
        path, lidar_topic=model.topic, frame_id=model.frame_id, pose_topic=GROUND_TRUTH_TOPIC
    ) as writer:
        out = _Ordered(writer)
        statics = [
            _transform(
                "base_link",
                model.frame_id,
                start_ns,
                0,
                0,
                height,
                0,
                None if mount is None else mount.quaternion(),
            )
        ]
        if config.gnss:
            statics.append(_transform("base_link", "gnss", start_ns, 0, 0, _GNSS_HEIGHT, 0))
        out.put(start_ns, "/tf_static", "tf2_msgs/msg/TFMessage", {"transforms": statics})
        for k in range(scans):
            t0 = k * sweep_s
            stamp = start_ns + round(t0 * 1e9)
            for i in range(k * per_sweep, (k + 1) * per_sweep):
                ns = start_ns + round(t_odom[i] * 1e9)
                ox, oy, oyaw = float(odom.x[i]), float(odom.y[i]), float(odom.yaw[i])
                out.put(
                    ns,
                    "/tf",
                    "tf2_msgs/msg/TFMessage",
                    {"transforms": [_transform("odom", "base_link", ns, ox, oy, 0.0, oyaw)]},
                )
                out.put(ns, "/odom", "nav_msgs/msg/Odometry", _odometry(ns, odom, i))
            # map -> odom at the sweep stamp: composes with odom -> base_link to the truth.
            i = k * per_sweep
            corr_yaw = float(gyaw[i] - odom.yaw[i])
            c, s = math.cos(corr_yaw), math.sin(corr_yaw)
            cx = float(gx[i] - (c * odom.x[i] - s * odom.y[i]))
            cy = float(gy[i] - (s * odom.x[i] + c * odom.y[i]))
            out.put(
                stamp,
                "/tf",
                "tf2_msgs/msg/TFMessage",
                {"transforms": [_transform("map", "odom", stamp, cx, cy, 0.0, corr_yaw)]},
            )
            out.put(
                stamp,
                GROUND_TRUTH_TOPIC,
                "geometry_msgs/msg/PoseStamped",
                {
                    "header": {"stamp": _stamp(stamp), "frame_id": "map"},
                    "pose": {
                        "position": {"x": float(gx[i]), "y": float(gy[i]), "z": height},
                        "orientation": _quat_z(float(gyaw[i]))
                        if mount is None
                        else mount.quaternion(float(gyaw[i])),
                    },
                },
            )
            if config.gnss:
                fix_bias = 0.98 * fix_bias + rng.normal(0.0, 0.1, 2)
                fix_ns = stamp + round(sweep_s * 0.5e9)
                fx, fy, _ = plan.drive.pose(t0 + sweep_s / 2)
                out.put(
                    fix_ns,
                    "/gnss/fix",
                    "sensor_msgs/msg/NavSatFix",
                    _fix(fix_ns, float(fx) + fix_bias[0], float(fy) + fix_bias[1], rng),
                )
            # The sweep: every column from where the sensor was when it fired.
            sx, sy, syaw = plan.drive.pose(t0 + col_t)
            pitch, roll = _attitude(plan, t0 + sweep_s / 2)
            if mount is None or traffic is None:
                sweep = cast_sweep(
                    scene,
                    model,
                    np.stack([sx, sy], 1),
                    syaw,
                    config.mount_height,
                    rng,
                    pitch=pitch,
                    roll=roll,
                )
                cloud = model.cloud(sweep.ranges, sweep.intensity)
            else:
                # Static town near the car plus that moment's traffic, cast with the mount's
                # tilt on top of the body's; rays ending on the car itself return nothing.
                reach = model.max_range + 20.0
                mx, my = float(np.mean(sx)), float(np.mean(sy))
                live = _merge(scene.near(mx, my, reach), traffic.at(t0 + sweep_s / 2, reach))
                sweep = cast_sweep(
                    live,
                    model,
                    np.stack([sx, sy], 1),
                    syaw,
                    height,
                    rng,
                    pitch=pitch + mount.pitch,
                    roll=roll + mount.roll,
                )
                ranges = np.where(own_body, np.float32(0.0), sweep.ranges)
                intensity = np.where(own_body, np.uint8(0), sweep.intensity)
                seen = rng.random(len(rig_range)) < 0.9  # the rig's own points, most sweeps
                ranges[rig_beam[seen], rig_col[seen]] = rig_range[seen]
                intensity[rig_beam[seen], rig_col[seen]] = 40
                cloud = model.cloud(ranges, intensity, directions=directions)
            out.put(
                stamp + round(sweep_s * 1e9) + _RECEIPT_NS, model.topic, "cloud", (stamp, cloud)
            )
            out.flush(before_ns=stamp)
            if progress is not None:
                progress(1)
        out.flush()
    return scans


def _attitude(plan: _Session, t: float) -> tuple[float, float]:
    """Pitch (nose up) and roll (left up) of the body: the road's slope under it, plus the
    suspension's answer to braking, accelerating and cornering (about 0.4 and 0.5 degrees per
    m/s^2, as for a passenger car)."""
    _, accel, lateral = plan.drive.kinematics(t)
    x, y, yaw = plan.drive.pose(t)
    gx, gy = plan.slope(x, y)
    c, s = math.cos(float(yaw)), math.sin(float(yaw))
    pitch = float(gx * c + gy * s) + math.radians(0.4) * float(accel)
    roll = float(-gx * s + gy * c) + math.radians(0.5) * float(lateral)
    return pitch, roll


def _odometry(ns: int, odom: Any, i: int) -> dict[str, Any]:
    cov = [0.0] * 36
    cov[0] = cov[7] = 0.05**2
    cov[35] = math.radians(1.0) ** 2
    twist_cov = [0.0] * 36
    twist_cov[0] = 0.02**2
    twist_cov[35] = math.radians(0.1) ** 2
    return {
        "header": {"stamp": _stamp(ns), "frame_id": "odom"},
        "child_frame_id": "base_link",
        "pose": {
            "pose": {
                "position": {"x": float(odom.x[i]), "y": float(odom.y[i]), "z": 0.0},
                "orientation": _quat_z(float(odom.yaw[i])),
            },
            "covariance": cov,
        },
        "twist": {
            "twist": {
                "linear": {"x": float(odom.speed[i]), "y": 0.0, "z": 0.0},
                "angular": {"x": 0.0, "y": 0.0, "z": float(odom.yaw_rate[i])},
            },
            "covariance": twist_cov,
        },
    }


def _fix(ns: int, east: float, north: float, rng: np.random.Generator) -> dict[str, Any]:
    """A GNSS fix of the antenna: metre-level noise on top of a slowly wandering bias."""
    noise = rng.normal(0.0, [0.4, 0.4, 0.8])
    lat, lon, alt = enu_to_geodetic(
        np.array([east + noise[0], north + noise[1], _GNSS_HEIGHT + noise[2]]), *_DATUM
    )
    return {
        "header": {"stamp": _stamp(ns), "frame_id": "gnss"},
        "status": {"status": 0, "service": 1},
        "latitude": float(lat),
        "longitude": float(lon),
        "altitude": float(alt),
        "position_covariance": [0.5**2, 0.0, 0.0, 0.0, 0.5**2, 0.0, 0.0, 0.0, 1.0**2],
        "position_covariance_type": 2,
    }


def write_fleet(
    out: str | Path,
    config: FleetConfig | None = None,
    *,
    progress: Callable[[int], None] | None = None,
) -> list[SessionLog]:
    """Write every session of ``config`` into folder ``out`` (one ``NN-kind.mcap`` each).

    ``progress`` is called with 1 after each scan. Logs appear whole or not at all.
    """
    config = config or FleetConfig()
    model = config.sensor_model()
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([config.seed, 5])
    logs = []
    for session, name, kind, lane in _sessions(config):
        start_ns = _EPOCH_NS + session.index * _DAY_NS + int(rng.integers(0, 10 * 3600)) * 10**9
        path = folder / f"{session.index:02d}-{name}.mcap"
        scans = _write_session(path, session, config, start_ns, progress)
        drive = session.drive
        logs.append(
            SessionLog(
                index=session.index,
                kind=kind,
                path=path,
                scans=scans,
                start_ns=start_ns,
                route_m=float(drive.arc_at(scans / model.rate_hz) - drive.arc_at(0.0)),
                lane=lane,
            )
        )
    return logs


def _sessions(config: FleetConfig) -> Iterator[tuple[_Session, str, SessionKind, int]]:
    """Each session with its file name, kind and lane, the town built once and each session's
    day made when it is written."""
    realistic = config.world == "realistic"
    if config.route is not None:
        route = read_route(config.route)
        corridor = generate_corridor(config.seed, route, realistic)
        for index, frames in enumerate(config.session_frames(route)):
            drive = route.drive(frames)
            traffic: _Traffic | None = (
                corridor_traffic(corridor, drive, config.seed, index) if realistic else None
            )
            session = _Session(index, drive, corridor.scene(index), traffic,
                               corridor.terrain_slope, config.route_scans(drive))  # fmt: skip
            yield session, f"frames-{frames}", "route", 0
        return
    model = config.sensor_model()
    blocks = config.town_blocks()
    town = generate_town(config.seed, blocks, blocks)
    streetscape = generate_streetscape(town) if realistic else None
    duration = config.scans_per_session / model.rate_hz
    for plan in plan_sessions(town.grid, config.seed, config.sessions, duration):
        if streetscape is None:
            scene, traffic = town.scene(plan.index), None
        else:
            scene = streetscape.scene(plan.index)
            traffic = generate_traffic(town.grid, config.seed, plan)
        session = _Session(plan.index, plan.drive, scene, traffic, town.terrain_slope,
                           config.scans_per_session)  # fmt: skip
        yield session, plan.kind, plan.kind, plan.lane

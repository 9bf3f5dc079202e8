"""The two worlds: classic unchanged to the byte, realistic deterministic, moving, and recorded
by vehicles that each mount their sensor their own way."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cvtstream.errors import ConfigError
from cvtstream.pipeline.synth import SynthStage
from cvtstream.sources.scans import read_scans
from cvtstream.synth import GROUND_TRUTH_TOPIC, FleetConfig, write_fleet
from cvtstream.synth.routes import plan_sessions
from cvtstream.synth.town import generate_town
from cvtstream.synth.traffic import generate_traffic

# sha256 over the bytes of both logs, in order, of the fleet below: the classic world must not
# change by accident. It was the bytes of commit 21007f2 (before the realistic world) until
# the first two sweeps of a session stopped being pitched 6-10 degrees by a standing start
# that the drive never made (motion.differences).
CLASSIC_SHA256 = "43e83191ee7fcaca7a7c73b3f827717468f5cb8a25558155c8d98bf0e7bfcff1"


def _tiny(world: str, sessions: int = 2, scans: int = 2, **extra: object) -> FleetConfig:
    return FleetConfig(
        sessions=sessions,
        scans_per_session=scans,
        sensor="vlp16",
        seed=7,
        blocks=4,
        world=world,  # type: ignore[arg-type]
        **extra,  # type: ignore[arg-type]
    )


def _digest(folder: Path, config: FleetConfig) -> str:
    h = hashlib.sha256()
    for log in write_fleet(folder, config):
        h.update(log.path.read_bytes())
    return h.hexdigest()


def test_the_classic_world_writes_the_same_bytes_as_before(tmp_path: Path) -> None:
    config = _tiny("classic", gnss=True)
    assert config == FleetConfig(sessions=2, scans_per_session=2, sensor="vlp16", seed=7,
                                 blocks=4, gnss=True)  # fmt: skip  # classic is the default
    assert _digest(tmp_path, config) == CLASSIC_SHA256


def test_the_realistic_world_is_deterministic_and_differs(tmp_path: Path) -> None:
    first = _digest(tmp_path / "a", _tiny("realistic"))
    assert _digest(tmp_path / "b", _tiny("realistic")) == first
    assert _digest(tmp_path / "c", _tiny("classic")) != first


def test_an_unknown_world_is_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="unknown world 'city'; known: classic, realistic"):
        FleetConfig(world="city")  # type: ignore[arg-type]
    assert SynthStage(out=Path("fleet"), world="realistic").world == "realistic"  # YAML too


def test_traffic_moves_between_sweeps() -> None:
    town = generate_town(7, 4, 4)
    (plan,) = plan_sessions(town.grid, 7, 1, 20.0)
    traffic = generate_traffic(town.grid, 7, plan)
    a, b = traffic.at(5.0, 120.0), traffic.at(5.1, 120.0)
    assert len(a.prisms) > 10 and len(a.cylinders) > 3  # vehicles and people near the car
    heights = a.prisms.zmax - a.prisms.zmin
    assert heights.max() > 2.0  # vans and trucks: taller boxes
    people = a.cylinders.zmax - a.cylinders.zmin
    assert people.min() >= 1.5 and people.max() <= 1.9 and a.cylinders.r.max() <= 0.3
    # Each vehicle of the next sweep is about 0.1 s x 6-13 m/s from where it was.
    pa = np.stack([a.prisms.cx, a.prisms.cy], 1)
    pb = np.stack([b.prisms.cx, b.prisms.cy], 1)
    moved = np.linalg.norm(pb[:, None] - pa[None], axis=2).min(axis=1)
    assert 0.3 < float(np.median(moved)) < 1.5
    ca = np.stack([a.cylinders.cx, a.cylinders.cy], 1)
    cb = np.stack([b.cylinders.cx, b.cylinders.cy], 1)
    walked = np.linalg.norm(cb[:, None] - ca[None], axis=2).min(axis=1)
    assert 0.05 < walked.max() < 0.2  # people walk (or stand) at 0.9-1.7 m/s
    again = generate_traffic(town.grid, 7, plan).at(5.0, 120.0)
    np.testing.assert_array_equal(again.prisms.cx, a.prisms.cx)


def _mounts(path: Path) -> list[tuple[float, float, float]]:
    """(height, pitch nose up, roll left up) in degrees of base_link -> velodyne."""
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        out = []
        for _, _, _, msg in reader.iter_decoded_messages(topics=["/tf_static"]):
            (tf,) = [t for t in msg.transforms if t.child_frame_id == "velodyne"]
            q, z = tf.transform.rotation, tf.transform.translation.z
            pitch = -math.asin(2 * (q.w * q.y - q.z * q.x))  # ROS' pitch is nose down
            roll = math.atan2(2 * (q.w * q.x + q.y * q.z), 1 - 2 * (q.x * q.x + q.y * q.y))
            out.append((z, math.degrees(pitch), math.degrees(roll)))
    return out


def test_each_vehicle_mounts_its_sensor_its_own_way(tmp_path: Path) -> None:
    logs = write_fleet(tmp_path, _tiny("realistic", sessions=3, scans=2))
    mounts = [m for log in logs for m in _mounts(log.path)]
    assert len(mounts) == 3
    for height, pitch, roll in mounts:
        assert 1.55 <= height <= 2.05 and abs(pitch) <= 2.0 and abs(roll) <= 1.0
    assert len({round(m[0], 6) for m in mounts}) == 3  # another vehicle every session
    assert len({round(m[1], 6) for m in mounts}) == 3
    assert max(abs(m[1]) for m in mounts) > 0.05
    for log, (height, _, _) in zip(logs, mounts, strict=True):
        tf = list(read_scans(log.path))
        truth = list(read_scans(log.path, poses=f"topic:{GROUND_TRUTH_TOPIC}"))
        for a, b in zip(tf, truth, strict=True):
            assert a.pose is not None and b.pose is not None
            np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)  # the truth is map->sensor
            assert a.pose[2, 3] == pytest.approx(height)
    # Classic: level, at the configured height, as before.
    (classic,) = write_fleet(tmp_path / "classic", _tiny("classic", sessions=1, scans=1))
    assert _mounts(classic.path) == [(1.73, 0.0, 0.0)]


def test_the_command_line_takes_the_world(tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "cvtstream", "synth", "--out", str(tmp_path / "f"),
             "--sessions", "1", "--scans-per-session", "1", "--sensor", "vlp16", "--blocks",
             "4", *args],
            capture_output=True, text=True, timeout=120, check=False,
        )  # fmt: skip

    refused = run("--world", "city")
    assert refused.returncode == 2 and "'city' is not one of 'classic', 'realistic'" in (
        refused.stderr
    )
    made = run("--world", "realistic", "--seed", "7")
    assert made.returncode == 0, made.stderr
    (log,) = sorted((tmp_path / "f").glob("*.mcap"))
    (mount,) = _mounts(log)
    assert mount != (1.73, 0.0, 0.0)


def test_the_recording_car_returns_a_few_points_of_its_own_in_the_realistic_world(
    tmp_path: Path,
) -> None:
    """KITTI's HDL-64E sees 4-6 fixed points of its own car or rack, 1.2-2.1 m out, in every
    sweep; the realistic world's cars do too, in the same place sweep after sweep."""
    from cvtstream.sources.scans import read_scans

    for world, expect in (("realistic", True), ("classic", False)):
        config = FleetConfig(sessions=1, scans_per_session=3, sensor="hdl64e", seed=1,
                             world=world)  # fmt: skip
        (log,) = write_fleet(tmp_path / world, config)
        near = []
        for scan in read_scans(log.path):
            p = scan.points
            h = np.hypot(p[:, 0], p[:, 1])
            own = p[(h > 1.15) & (h < 2.05) & (p[:, 2] < -0.4)]
            near.append({(round(float(x), 1), round(float(y), 1)) for x, y in own[:, :2]})
        if expect:  # in the same places sweep after sweep (traffic passes by)
            assert 3 <= len(near[0] & near[1] & near[2]) <= 9, near
        else:
            assert not any(near)

"""GNSS priors in the pose graph, from fixes in real MCAP logs: they take out the drift that
loops cannot (one session, no loop at all), put the solution in the datum's east-north-up
frame, honour the antenna's lever arm, thin the fixes as asked without bridging a gap, and a
session whose log gives no fixes is named and still merged over its loops."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cvtstream.errors import ConfigError
from cvtstream.geometry import enu_to_geodetic
from cvtstream.posegraph import (
    GnssSettings,
    build_graph,
    gnss_priors,
    optimize,
    trajectory_error,
)
from cvtstream.sources.session_writer import SessionWriter
from tests.posegraph.scenario import (
    F64,
    Match,
    Session,
    _loop_route,
    _odometry,
    _revisits,
    _truths,
    _write_index,
    _write_matches,
    scan_stamps,
)

pytest.importorskip("gtsam")

DATUM = (48.1374, 11.5755, 520.0)  # where the scenario's map frame starts
LEVER = np.array([0.5, 0.0, 0.2])  # the antenna in the sensor frame: ahead and above


def _tf(parent: str, child: str, x: float, z: float) -> Any:
    return {
        "header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": {"x": x, "y": 0.0, "z": z},
            "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
    }


def _write_log(
    folder: Path,
    number: int,
    s: Session,
    *,
    noise_m: float = 0.3,
    gap_s: tuple[float, float] = (0, 0),
) -> None:
    """``s``'s log: the static transforms, and a fix of the antenna's true position (white
    noise of ``noise_m``) at each scan's stamp, none between ``gap_s`` seconds in."""
    rng = np.random.default_rng(number)
    stamps = scan_stamps(number, len(s.truth))
    antenna = np.einsum("kij,j->ki", s.truth[:, :3, :3], LEVER) + s.truth[:, :3, 3]
    enu = antenna + rng.normal(0.0, noise_m, antenna.shape)
    lat, lon, alt = enu_to_geodetic(enu, *DATUM)
    with SessionWriter(folder / f"{s.name}.mcap", frame_id="velodyne") as w:
        tf = {"transforms": [_tf("base_link", "velodyne", 0.0, 1.7),
                             _tf("base_link", "gnss", LEVER[0], 1.7 + LEVER[2])]}  # fmt: skip
        w.write_message("/tf_static", "tf2_msgs/msg/TFMessage", tf, int(stamps[0]) - 10**9)
        for k, ns in enumerate(stamps.tolist()):
            t = (ns - stamps[0]) / 1e9
            if gap_s[0] <= t < gap_s[1]:
                continue
            sec, nsec = divmod(ns, 10**9)
            w.write_message("/gnss/fix", "sensor_msgs/msg/NavSatFix", {
                "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "gnss"},
                "status": {"status": 0, "service": 1},
                "latitude": float(lat[k]), "longitude": float(lon[k]), "altitude": float(alt[k]),
                "position_covariance": [noise_m**2, 0, 0, 0, noise_m**2, 0, 0, 0, noise_m**2],
                "position_covariance_type": 2,
            }, ns)  # fmt: skip


@pytest.fixture(scope="module")
def drive() -> Session:
    truth = _loop_route(400, 2.0, 30.0)  # 40 s twice round a 30 m circle
    return Session("drive", truth, _odometry(truth, seed=5))


def _rejected_only(out: Path, s: Session) -> Path:
    """A matches folder whose one candidate registration rejected: no loop edge at all."""
    return _write_matches(out, [Match(s, 200, s, 10, status="rejected")])


def _absolute_error(poses: F64, truth: F64) -> float:
    """Mean distance without any alignment: the datum's frame is the truth's."""
    return float(np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1).mean())


def test_gnss_takes_out_drift_that_no_loop_reaches_in_the_datums_frame(
    tmp_path: Path, drive: Session
) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    _write_log(logs, 0, drive)
    index = _write_index(tmp_path / "idx", [drive], logs=logs)
    graph = build_graph(index, _rejected_only(tmp_path / "m", drive))
    assert len(graph.loops) == 0
    priors = gnss_priors(graph, index, GnssSettings(datum=DATUM))
    assert len(priors) == 40 and priors.sessions == ["drive"] and not priors.problems
    np.testing.assert_allclose(priors.lever_m, np.tile(LEVER, (40, 1)), atol=1e-9)
    result = optimize(graph, gnss=priors)
    assert result.datum == DATUM and result.merged == ["drive"] and result.gnss_priors == 40
    truth = _truths([drive])
    before = trajectory_error(graph.vertices, truth).per_session["drive"]
    after = trajectory_error(result.trajectories(), truth).per_session["drive"]
    assert before > 2.0 and after <= 0.25 * before
    assert _absolute_error(result.poses["drive"], drive.truth) < 0.35  # 40 fixes, 0.3 m each
    # A prior at every scan: closer; ignoring the lever arm puts the sensor where the antenna
    # is, half a metre ahead.
    dense = gnss_priors(graph, index, GnssSettings(datum=DATUM, every_s=0.0))
    assert _absolute_error(optimize(graph, gnss=dense).poses["drive"], drive.truth) < 0.2
    armless = dataclasses.replace(dense, lever_m=np.zeros_like(dense.lever_m))
    shifted = _absolute_error(optimize(graph, gnss=armless).poses["drive"], drive.truth)
    assert shifted > 0.4
    # Without a datum the first prior is the origin: the same solution, moved.
    own = optimize(graph, gnss=gnss_priors(graph, index))
    assert own.datum is not None and own.datum != DATUM
    assert trajectory_error(own.trajectories(), truth).per_session["drive"] < after + 0.01


def test_thinning_and_gaps(tmp_path: Path, drive: Session) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    _write_log(logs, 0, drive, gap_s=(10.0, 20.0))
    index = _write_index(tmp_path / "idx", [drive], logs=logs)
    graph = build_graph(index, _rejected_only(tmp_path / "m", drive))
    every = gnss_priors(graph, index, GnssSettings(every_s=0.0))
    t = (graph.vertices["drive"].stamp_ns[every.vertex] - scan_stamps(0, 1)[0]) / 1e9
    # Each scan (stamped 7 ns after its fix) with a fix on both sides: not the last one, none
    # in the gap and not the one before it.
    assert len(every) == 298
    assert not ((t > 9.85) & (t < 20.0)).any()
    assert len(gnss_priors(graph, index, GnssSettings(every_s=5.0))) == 6
    loose = gnss_priors(graph, index, GnssSettings(every_s=0.0, max_gap_s=11.0))
    assert len(loose) == 399  # the gap bridged


def test_a_session_without_fixes_is_named_and_merged_over_its_loops(
    tmp_path: Path, drive: Session
) -> None:
    later_truth = drive.truth[100:260]
    later = Session("later", later_truth, _odometry(later_truth, seed=8, scale=0.98))
    logs = tmp_path / "logs"
    logs.mkdir()
    _write_log(logs, 0, drive)  # later.mcap is never written
    index = _write_index(tmp_path / "idx", [drive, later], logs=logs)
    matches = _write_matches(tmp_path / "m", _revisits(later, drive, every=5))
    graph = build_graph(index, matches)
    priors = gnss_priors(graph, index, GnssSettings(datum=DATUM))
    assert priors.sessions == ["drive"]
    assert set(priors.problems) == {"later"} and "later.mcap" in priors.problems["later"]
    result = optimize(graph, gnss=priors)
    assert result.merged == ["drive", "later"] and result.unconnected == []
    assert _absolute_error(result.poses["later"], later_truth) < 0.3


def test_a_session_neither_fixes_nor_loops_reach_stays_in_its_own_frame(
    tmp_path: Path, drive: Session
) -> None:
    far = Session("far", drive.truth[:80], _odometry(drive.truth[:80], seed=3))
    logs = tmp_path / "logs"
    logs.mkdir()
    _write_log(logs, 0, drive)
    index = _write_index(tmp_path / "idx", [drive, far], logs=logs)
    graph = build_graph(index, _rejected_only(tmp_path / "m", drive))
    result = optimize(graph, gnss=gnss_priors(graph, index, GnssSettings(datum=DATUM)))
    assert result.merged == ["drive"] and result.unconnected == ["far"]
    np.testing.assert_allclose(result.poses["far"], graph.vertices["far"].poses, atol=1e-3)


def test_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match="gnss settings: datum"):
        GnssSettings(datum=(91.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="every_s"):
        GnssSettings(every_s=-1.0)


def test_fixes_are_read_from_logs_moved_since_indexing_under_logs(
    tmp_path: Path, drive: Session
) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    _write_log(logs, 0, drive)
    index = _write_index(tmp_path / "idx", [drive], logs=logs)  # absolute, as imports store
    graph = build_graph(index, _rejected_only(tmp_path / "m", drive))
    logs.rename(tmp_path / "moved")
    lost = gnss_priors(graph, index, GnssSettings(datum=DATUM))
    assert len(lost) == 0 and "log not found" in lost.problems["drive"]
    found = gnss_priors(graph, index, GnssSettings(datum=DATUM), logs=tmp_path / "moved")
    assert len(found) == 40 and not found.problems

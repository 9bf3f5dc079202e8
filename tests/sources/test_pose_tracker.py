"""The streaming PoseTracker: tf trees, pose topics, fixes, auto, memory, a real nav2 log."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cvtstream.errors import ConfigError
from cvtstream.geometry import geodetic_to_enu
from cvtstream.sources.pose_messages import POSE_SCHEMAS, samples_from_message
from cvtstream.sources.pose_samples import FixSample, PoseSample, Sample, TransformSample
from cvtstream.sources.pose_source import (
    Auto,
    NavSatFix,
    NoPoses,
    Tf,
    Topic,
    TrackedSource,
)
from cvtstream.sources.pose_tracker import LookupStatus, PoseTracker
from tests.conftest import shared_path
from tests.pose_helpers import angle_between, rot_z

S = 1_000_000_000
MS = 1_000_000

READY, WAIT, NONE = LookupStatus.READY, LookupStatus.WAIT, LookupStatus.NONE

# ------------------------------------------------------------------------------ tf


def tfs(parent: str, child: str, t: int, m: np.ndarray, static: bool = False) -> TransformSample:
    return TransformSample(parent, child, t, m, static)


LASER = rot_z(math.pi / 2, (0.2, 0.0, 0.3))  # base_link_from_laser


def nav2_like(tracker: PoseTracker, until_s: float = 1.0) -> None:
    """map->odom at 0 s only, odom->base_link at 50 Hz moving +1 m/s in x, static laser."""
    tracker.add(tfs("base_link", "laser", 0, LASER, static=True))
    tracker.add(tfs("map", "odom", 0, rot_z(0.0, (10.0, 0.0, 0.0))))
    for k in range(int(until_s * 50) + 1):
        tracker.add(tfs("odom", "base_link", k * 20 * MS, rot_z(0.0, (k * 0.02, 0.0, 0.0))))


def test_tf_wait_then_ready_with_sparse_map_odom() -> None:
    tracker = PoseTracker(Tf(), fixed_frame="map")
    assert tracker.lookup("laser", 0).status is WAIT  # nothing seen yet
    none = tracker.lookup("laser", 0, final=True)
    assert none.status is NONE and "not connected" in (none.reason or "")

    nav2_like(tracker)
    waiting = tracker.lookup("laser", 500 * MS)
    assert waiting.status is WAIT and "map->odom" in (waiting.reason or "")
    final = tracker.lookup("laser", 500 * MS, final=True)
    assert final.status is NONE and "after last pose" in (final.reason or "")
    assert final.matrix is None

    # the next sparse map->odom correction arrives: the lookup in between is now answerable
    tracker.add(tfs("map", "odom", 1 * S, rot_z(0.2, (10.0, 2.0, 0.0))))
    got = tracker.lookup("laser", 500 * MS)
    assert got.status is READY and got.source == "tf:map->laser" and got.reason is None
    assert got.matrix is not None
    expected = rot_z(0.1, (10.0, 1.0, 0.0)) @ rot_z(0.0, (0.5, 0.0, 0.0)) @ LASER
    np.testing.assert_allclose(got.matrix, expected, atol=1e-12)
    exact = tracker.lookup("laser", 1 * S)
    assert exact.matrix is not None
    np.testing.assert_allclose(
        exact.matrix, rot_z(0.2, (10.0, 2.0, 0.0)) @ rot_z(0.0, (1.0, 0, 0)) @ LASER, atol=1e-12
    )

    before = tracker.lookup("laser", -1)
    assert before.status is NONE and "before first pose" in (before.reason or "")
    # beyond the newest odom->base_link sample: more may come, so WAIT, not a guess
    assert tracker.lookup("laser", 1 * S + 1).status is WAIT
    assert tracker.lookup("laser", 1 * S + 1, final=True).status is NONE
    # the static edge alone has no time limits
    base = tracker.lookup("map", 123 * S)
    assert base.status is READY and base.matrix is not None
    np.testing.assert_array_equal(base.matrix, np.eye(4))


def test_tf_root_fixed_frame_and_lca() -> None:
    tracker = PoseTracker(Tf())
    nav2_like(tracker)
    tracker.add(tfs("map", "odom", 1 * S, rot_z(0.0, (10.0, 0.0, 0.0))))
    got = tracker.lookup("laser", 250 * MS)
    assert got.status is READY and got.source == "tf:map->laser"

    in_odom = PoseTracker(Tf(), fixed_frame="odom")
    nav2_like(in_odom)
    got = in_odom.lookup("laser", 250 * MS)  # map->odom is not on the path: no wait for it
    assert got.status is READY and got.matrix is not None
    np.testing.assert_allclose(got.matrix, rot_z(0.0, (0.25, 0, 0)) @ LASER, atol=1e-12)

    gps = rot_z(0.0, (-0.5, 0.0, 1.0))
    sibling = PoseTracker(Tf(), fixed_frame="gps")
    nav2_like(sibling)
    sibling.add(tfs("base_link", "gps", 0, gps, static=True))
    got = sibling.lookup("laser", 250 * MS)
    assert got.status is READY and got.matrix is not None
    np.testing.assert_allclose(got.matrix, np.linalg.inv(gps) @ LASER, atol=1e-12)


def test_tf_reparenting_latest_parent_wins_and_cycles() -> None:
    tracker = PoseTracker(Tf(), fixed_frame="map")
    nav2_like(tracker)
    tracker.add(tfs("map", "odom", 1 * S, rot_z(0.0, (10.0, 0.0, 0.0))))
    mount = rot_z(0.0, (0.0, 0.0, 1.0))
    tracker.add(tfs("base_link", "mount", 0, mount, static=True))
    tracker.add(tfs("mount", "laser", 0, np.eye(4), static=True))
    got = tracker.lookup("laser", 0)
    assert got.matrix is not None
    np.testing.assert_allclose(got.matrix[:3, 3], [10.0, 0.0, 1.0], atol=1e-12)

    # a transform that makes map a child of base_link closes a loop: never READY
    tracker.add(tfs("base_link", "map", 0, np.eye(4), static=True))
    assert tracker.lookup("laser", 0).status is WAIT
    cyc = tracker.lookup("laser", 0, final=True)
    assert cyc.status is NONE and "cycle" in (cyc.reason or "")


def test_out_of_order_and_repeated_stamps() -> None:
    tracker = PoseTracker(Tf())
    for t, x in [(0, 0.0), (2 * S, 2.0), (1 * S, 5.0), (1 * S, 1.0)]:
        tracker.add(tfs("map", "base", t, rot_z(0.0, (x, 0.0, 0.0))))
    got = tracker.lookup("base", 1 * S)
    assert got.matrix is not None and got.matrix[0, 3] == 1.0  # the re-sent stamp replaced
    got = tracker.lookup("base", 500 * MS)
    assert got.matrix is not None and got.matrix[0, 3] == pytest.approx(0.5)


# ------------------------------------------------------------------------------ topics


def odom_sample(
    t: int, x: float, child: str | None = "base_link", topic: str = "/odom"
) -> PoseSample:
    return PoseSample(topic, "odom", child, t, rot_z(0.0, (x, 0.0, 0.0)))


def test_topic_composes_child_frame_with_static_tf() -> None:
    tracker = PoseTracker(Topic("/odom"))
    tracker.add(odom_sample(0, 0.0))
    tracker.add(odom_sample(1 * S, 1.0))
    # frame of the scan is not yet connected to base_link: the static tf may still come
    waiting = tracker.lookup("laser", 500 * MS)
    assert waiting.status is WAIT and "base_link" in (waiting.reason or "")
    assert tracker.lookup("laser", 500 * MS, final=True).status is NONE
    ok = tracker.lookup("base_link", 500 * MS)
    assert ok.status is READY and ok.source == "topic:/odom" and ok.matrix is not None
    assert ok.matrix[0, 3] == pytest.approx(0.5)

    tracker.add(tfs("base_link", "laser", 0, LASER, static=True))
    got = tracker.lookup("laser", 500 * MS)
    assert got.status is READY and got.matrix is not None
    np.testing.assert_allclose(got.matrix, rot_z(0.0, (0.5, 0, 0)) @ LASER, atol=1e-12)
    assert tracker.lookup("laser", 2 * S).status is WAIT
    assert tracker.lookup("laser", -5).status is NONE


def test_topic_without_child_is_the_sensor_pose() -> None:
    tracker = PoseTracker(Topic("/gt"))
    assert tracker.lookup("velodyne", 0).status is WAIT
    missing = tracker.lookup("velodyne", 0, final=True)
    assert missing.status is NONE and "/gt" in (missing.reason or "")
    tracker.add(odom_sample(0, 3.0, child=None, topic="/gt"))
    tracker.add(odom_sample(5, 9.0, child=None, topic="/other"))  # not the chosen topic
    got = tracker.lookup("velodyne", 0)
    assert got.status is READY and got.matrix is not None and got.matrix[0, 3] == 3.0
    assert tracker.sample_count == 1


def fix(t: int, lat: float, lon: float, status: int = 0, alt: float = 100.0) -> FixSample:
    return FixSample("/gps/fix", "gps", t, lat, lon, alt, status)


def test_navsatfix_enu_from_first_valid_fix() -> None:
    tracker = PoseTracker(NavSatFix("/gps/fix"))
    tracker.add(fix(0, 10.0, 10.0, status=-1))  # no fix: neither origin nor sample
    tracker.add(fix(1 * S, 49.0, 8.0, alt=math.nan))  # non-finite: ignored too
    assert tracker.lookup("base", 1 * S).status is WAIT
    tracker.add(fix(2 * S, 49.0, 8.0))
    tracker.add(fix(4 * S, 49.0 + 1e-5, 8.0, alt=102.0))
    got = tracker.lookup("velodyne", 3 * S)
    assert got.status is READY and got.source == "navsatfix:/gps/fix" and got.matrix is not None
    north = geodetic_to_enu(49.0 + 1e-5, 8.0, 102.0, 49.0, 8.0, 100.0)
    np.testing.assert_allclose(got.matrix[:3, 3], north / 2, atol=1e-9)
    np.testing.assert_array_equal(got.matrix[:3, :3], np.eye(3))
    assert tracker.lookup("velodyne", 1 * S).status is NONE  # before the first valid fix


def test_auto_priorities() -> None:
    tracker = PoseTracker()
    assert tracker.lookup("laser", 0).status is WAIT
    nothing = tracker.lookup("laser", 0, final=True)
    assert nothing.status is NONE and nothing.reason == "no pose source"

    tracker.add(fix(0, 49.0, 8.0))
    assert tracker.lookup("laser", 0).source == "navsatfix:/gps/fix"
    tracker.add(odom_sample(0, 1.0))
    assert tracker.lookup("laser", 0).source == "topic:/odom"  # WAIT for tf base_link->laser
    tracker.add(odom_sample(0, 2.0, child=None, topic="/amcl_pose"))
    got = tracker.lookup("laser", 0)
    assert got.source == "topic:/amcl_pose" and got.status is READY  # PoseStamped over Odometry
    tracker.add(tfs("map", "laser", 0, rot_z(0.0, (7.0, 0.0, 0.0))))
    got = tracker.lookup("laser", 0)
    assert got.source == "tf:map->laser" and got.matrix is not None and got.matrix[0, 3] == 7.0


def test_none_source_and_bad_horizon() -> None:
    tracker = PoseTracker(NoPoses())
    tracker.add(tfs("map", "laser", 0, np.eye(4)))
    assert tracker.lookup("laser", 0).status is NONE
    assert tracker.sample_count == 0
    with pytest.raises(ConfigError):
        PoseTracker(Tf(), horizon_ns=0)


# ------------------------------------------------------------------------------ memory


def test_pruning_keeps_memory_bounded() -> None:
    horizon = 1 * S
    tracker = PoseTracker(Auto(), fixed_frame="map", horizon_ns=horizon)
    tracker.add(tfs("base_link", "laser", 0, LASER, static=True))
    m = rot_z(0.0)
    peak = 0
    n = 100_000
    for k in range(n):  # 100 Hz for 1000 s, plus a pose topic at the same rate
        t = k * 10 * MS
        tracker.add(tfs("map", "base_link", t, m))
        if k % 10 == 0:
            tracker.add(odom_sample(t, 0.0))
        if k % 97 == 0:
            peak = max(peak, tracker.sample_count)
    # 110k samples fed; held: 1 s of 100 Hz tf + 10 Hz topic + 1 static, plus the stale
    # quarter that batch deletion lets accumulate (measured peak 148)
    assert 112 <= peak < 200
    last = (n - 1) * 10 * MS
    assert tracker.lookup("laser", last - horizon // 2).status is READY
    old = tracker.lookup("laser", 5 * S)
    assert old.status is NONE and "pruned" in (old.reason or "")

    # explicit prune: one sample at or before the cut is kept, so the cut stamp still works
    cut = last - 100 * MS - 5 * MS
    tracker.prune(cut)
    assert tracker.lookup("laser", cut).status is READY
    assert tracker.lookup("laser", cut - 10 * MS).status is NONE
    assert tracker.sample_count <= 1 + 12 + 3


# ------------------------------------------------------------------------------ real nav2 log


def _read_samples(path: Path) -> list[tuple[str, str, Sample]]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: list[tuple[str, str, Sample]] = []
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _, msg in reader.iter_decoded_messages(log_time_order=True):
            if schema is not None and schema.name in POSE_SCHEMAS:
                for s in samples_from_message(schema.name, channel.topic, msg):
                    out.append((schema.name, channel.topic, s))
    return out


@pytest.fixture(scope="module")
def nav2() -> list[Sample]:
    nav2_log = shared_path("data", "poses", "nav2_turtlebot.mcap")
    return [s for _, _, s in _read_samples(nav2_log)]


def _fed(samples: list[Sample], source: TrackedSource, **kw: Any) -> PoseTracker:
    tracker = PoseTracker(source, horizon_ns=10**15, **kw)
    for s in samples:
        tracker.add(s)
    return tracker


def _poses(samples: list[Sample], topic: str) -> list[PoseSample]:
    return [s for s in samples if isinstance(s, PoseSample) and s.source == topic]


def test_nav2_tf_tree_shape(nav2: list[Sample]) -> None:
    edges = {(s.parent, s.child, s.static) for s in nav2 if isinstance(s, TransformSample)}
    # TurtleBot 4 under nav2: amcl's map->odom and the base's odom->base_link on /tf;
    # base_footprint hangs *below* base_link, the lidar two static steps below it
    for edge in [
        ("map", "odom", False),
        ("odom", "base_link", False),
        ("base_link", "base_footprint", True),
        ("base_link", "shell_link", True),
        ("shell_link", "rplidar_link", True),
    ]:
        assert edge in edges
    assert len({(p, c) for p, c, _ in edges}) == len(edges)  # no edge is both static and not
    counts = {
        (p, c): sum(
            1 for s in nav2 if isinstance(s, TransformSample) and (s.parent, s.child) == (p, c)
        )
        for p, c in [("map", "odom"), ("odom", "base_link")]
    }
    assert counts[("map", "odom")] == 921 and counts[("odom", "base_link")] == 2639


def test_nav2_tf_chain_ready_inside_coverage(nav2: list[Sample]) -> None:
    tracker = _fed(nav2, Auto())
    map_odom = [s.stamp_ns for s in nav2 if isinstance(s, TransformSample) and s.parent == "map"]
    odom = _poses(nav2, "/odom")
    lo, hi = max(map_odom[0], odom[0].stamp_ns), min(map_odom[-1], odom[-1].stamp_ns)
    stamps = np.linspace(lo, hi, 200).astype(np.int64)
    for frame in ("base_link", "rplidar_link"):
        for t in stamps:
            got = tracker.lookup(frame, int(t))
            assert got.status is READY, got.reason
            assert got.source == f"tf:map->{frame}"
    # (d) before the first sample of a needed edge: NONE even while the log goes on
    early = tracker.lookup("base_link", map_odom[0] - 1)
    assert early.status is NONE and "map->odom" in (early.reason or "")
    assert tracker.lookup("base_link", odom[0].stamp_ns - 1).status is NONE


def test_nav2_streaming_lookups_at_amcl_stamps(nav2: list[Sample]) -> None:
    """Fed in log order with the default horizon, as the reader will: no answer is lost."""
    tracker = PoseTracker(Auto())
    pending: list[int] = []
    results = {}
    for s in nav2:
        tracker.add(s)
        if isinstance(s, PoseSample) and s.source == "/amcl_pose":
            pending.append(s.stamp_ns)
        still = []
        for t in pending:
            got = tracker.lookup("rplidar_link", t)
            if got.status is WAIT:
                still.append(t)
            else:
                results[t] = got
        pending = still
    for t in pending:
        results[t] = tracker.lookup("rplidar_link", t, final=True)
    statuses = [results[t].status for t in sorted(results)]
    # the first amcl pose (924.1 s) predates all of /tf (928.8 s): the only NONE
    assert statuses[0] is NONE and statuses[1:] == [READY] * (len(statuses) - 1)
    assert len(statuses) == 135
    assert tracker.sample_count < 2000


def test_nav2_odom_topic_equals_tf_odom_chain(nav2: list[Sample]) -> None:
    topic = _fed(nav2, Topic("/odom"))
    tf = _fed(nav2, Tf(), fixed_frame="odom")
    odom = _poses(nav2, "/odom")
    assert {s.child for s in odom} == {"base_link"} and {s.frame for s in odom} == {"odom"}
    worst = 0.0
    for s in odom[::5]:
        for frame in ("base_link", "base_footprint", "rplidar_link"):
            a = topic.lookup(frame, s.stamp_ns)
            b = tf.lookup(frame, s.stamp_ns)
            assert a.status is READY and b.status is READY
            assert a.matrix is not None and b.matrix is not None
            worst = max(worst, float(np.abs(a.matrix - b.matrix).max()))
    # /odom and /tf odom->base_link are the same numbers at the same stamps
    assert worst < 1e-12
    # between stamps both interpolate the same way
    mid = (odom[10].stamp_ns + odom[11].stamp_ns) // 2
    a, b = topic.lookup("rplidar_link", mid), tf.lookup("rplidar_link", mid)
    assert a.matrix is not None and b.matrix is not None
    np.testing.assert_allclose(a.matrix, b.matrix, atol=1e-12)


def test_nav2_amcl_pose_against_tf(nav2: list[Sample]) -> None:
    """amcl_pose(t) vs tf map->base_link(t): close, but not equal.

    nav2's amcl stamps the map->odom it publishes with the scan stamp + transform_tolerance
    (1.0 s), so tf at t still carries the previous correction. The exact relation is
    amcl_pose(t) = map_from_odom(t + 1 s) @ odom_from_base_link(t).
    """
    amcl = _fed(nav2, Topic("/amcl_pose"))
    tf = _fed(nav2, Tf(), fixed_frame="map")
    poses = _poses(nav2, "/amcl_pose")
    assert len(poses) == 135 and {s.child for s in poses} == {None}
    map_odom = {
        s.stamp_ns: s.matrix for s in nav2 if isinstance(s, TransformSample) and s.parent == "map"
    }
    dists, angles, exact = [], [], []
    for s in poses:
        a = amcl.lookup("base_link", s.stamp_ns)
        assert a.status is READY and a.matrix is not None
        np.testing.assert_array_equal(a.matrix, s.matrix)
        b = tf.lookup("base_link", s.stamp_ns, final=True)
        if b.status is not READY:
            assert "before first pose" in (b.reason or "")
            continue
        assert b.matrix is not None
        dists.append(float(np.linalg.norm(a.matrix[:3, 3] - b.matrix[:3, 3])))
        angles.append(math.degrees(angle_between(a.matrix, b.matrix)))
        correction = map_odom.get(s.stamp_ns + 1 * S)
        if correction is not None:
            odom_base = tf.lookup("odom", s.stamp_ns)
            assert odom_base.matrix is not None
            composed = correction @ np.linalg.inv(odom_base.matrix) @ b.matrix
            exact.append(float(np.abs(composed - a.matrix).max()))
    assert len(dists) == 134
    # measured: median 3.3 cm / 0.85 deg, worst 15 cm / 3.2 deg
    assert float(np.median(dists)) < 0.05 and max(dists) < 0.2
    assert float(np.median(angles)) < 1.0 and max(angles) < 4.0
    assert len(exact) >= 125 and max(exact) < 1e-9

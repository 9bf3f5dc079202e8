"""The town generated around a real route: clear roads, furnished once, changing by the day."""

from __future__ import annotations

import numpy as np
import pytest

from cvtstream.synth.corridor import generate_corridor
from cvtstream.synth.route import FrameRange, Route, read_route
from cvtstream.synth.route_traffic import corridor_traffic
from cvtstream.synth.scene import Scene
from tests.conftest import shared_path


@pytest.fixture(scope="module")
def kitti00() -> Route:
    return read_route(shared_path("data", "real", "bevplace-kitti", "00", "pose.txt"))


def _footprints(scene: Scene, below: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the plan outline of every primitive reaching lower than ``below`` metres
    (prism corners and edge midpoints, round things' rims at 8 bearings) and each point's
    primitive kind (0 prism, 1 round)."""
    p = scene.prisms
    du = np.array([1, 1, -1, -1, 1, -1, 0, 0], dtype=np.float64)
    dv = np.array([1, -1, 1, -1, 0, 0, 1, -1], dtype=np.float64)
    c, s = np.cos(p.yaw)[:, None], np.sin(p.yaw)[:, None]
    u, v = p.hx[:, None] * du, p.hy[:, None] * dv
    prism_pts = np.stack([p.cx[:, None] + c * u - s * v, p.cy[:, None] + s * u + c * v], 2)
    low = (p.zmax > 0.2)[:, None].repeat(8, 1)  # the sidewalk slabs are only 15 cm high
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    round_pts = []
    for prim in (scene.cylinders, scene.ellipsoids):
        prim = prim.take(np.flatnonzero(prim.zmin < below))
        round_pts.append(
            np.stack(
                [prim.cx[:, None] + prim.r[:, None] * np.cos(a),
                 prim.cy[:, None] + prim.r[:, None] * np.sin(a)], 2
            ).reshape(-1, 2)
        )  # fmt: skip
    pts = np.concatenate([prism_pts[low].reshape(-1, 2), *round_pts])
    return pts, np.r_[np.zeros(int(low.sum())), np.ones(len(pts) - int(low.sum()))]


def test_nothing_stands_on_the_route_and_every_street_is_lined(kitti00: Route) -> None:
    from scipy.spatial import cKDTree

    corridor = generate_corridor(5, kitti00, realistic=True)
    scene = corridor.scene(0)
    pts, _ = _footprints(scene, below=2.2)
    tree = cKDTree(pts)
    route = np.stack([kitti00.x, kitti00.y], axis=1)
    clear, _ = tree.query(route)
    # The car drives in its lane: nothing lower than its roof within 1.2 m of its track (its
    # own half width plus the mirrors), anywhere on the 3.7 km; crowns over the road hang
    # higher.
    assert clear.min() > 1.2, clear.min()
    # ... and every stretch has something beside it within 12 m on some side: the streets are
    # lined, not open fields (KITTI 00 is a residential district).
    near = tree.query_ball_point(route[::10], 12.0, return_length=True)
    assert (near > 0).mean() > 0.98
    # Realistic clutter exists and the classic world has none of it.
    classic = generate_corridor(5, kitti00, realistic=False).scene(0)
    assert len(scene.ellipsoids) > len(classic.ellipsoids) + 1000
    assert len(scene.prisms) > len(classic.prisms) + 400


def test_a_revisited_street_is_the_same_street(kitti00: Route) -> None:
    """Frame 3300 drives where frame 2358 drove (0.1 m apart): the same buildings and trees
    stand around both, not a second set generated for the second pass."""
    corridor = generate_corridor(5, kitti00, realistic=True)
    scene = corridor.scene(0)

    def around(frame: int) -> set[tuple[float, float]]:
        b = scene.prisms
        near = np.hypot(b.cx - kitti00.x[frame], b.cy - kitti00.y[frame]) < 25.0
        return set(zip(b.cx[near].round(3).tolist(), b.cy[near].round(3).tolist(), strict=True))

    first, again = around(2358), around(3300)
    assert len(first) > 30
    assert len(first & again) / len(first | again) > 0.8
    # No two buildings stand inside each other where passes meet: building centres are
    # further apart than a metre.
    b = corridor.buildings
    from scipy.spatial import cKDTree

    pairs = cKDTree(np.stack([b.cx, b.cy], 1)).query_pairs(1.0)
    assert len(pairs) == 0


def test_the_town_changes_between_days_and_is_deterministic(kitti00: Route) -> None:
    a = generate_corridor(5, kitti00, realistic=True)
    b = generate_corridor(5, kitti00, realistic=True)
    assert np.array_equal(a.scene(2).prisms.cx, b.scene(2).prisms.cx)
    day0, day1 = a.scene(0), a.scene(1)
    # Parked cars come and go: the prisms differ, the fixed part does not.
    assert len(day0.prisms) != len(day1.prisms) or not np.array_equal(
        day0.prisms.cx, day1.prisms.cx
    )
    assert np.array_equal(a.fixed.prisms.cx, generate_corridor(5, kitti00, True).fixed.prisms.cx)
    other = generate_corridor(6, kitti00, realistic=True)
    assert not np.array_equal(other.buildings.cx[:20], a.buildings.cx[:20])


def test_traffic_moves_in_the_lanes_and_keeps_off_the_recording_car(kitti00: Route) -> None:
    corridor = generate_corridor(5, kitti00, realistic=True)
    drive = kitti00.drive(FrameRange(0, 600))
    traffic = corridor_traffic(corridor, drive, 5, 0)
    seen = 0
    for t in np.arange(0.0, 60.0, 2.0):
        snap = traffic.at(float(t), 60.0)
        ex, ey, _ = drive.pose(float(t))
        d = np.hypot(snap.prisms.cx - ex, snap.prisms.cy - ey)
        assert (d > 6.0).all()  # no vehicle inside or touching the car
        seen += len(snap.prisms) + len(snap.cylinders)
        later = traffic.at(float(t) + 1.0, 60.0)
        if len(snap.prisms) and len(later.prisms):
            assert not np.array_equal(snap.prisms.cx[:1], later.prisms.cx[:1])
    assert seen > 0

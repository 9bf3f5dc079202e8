"""The bird's-eye density renderer reproduces the real bevplace-kitti images from the real
scans, and the statistics that judge simulated sweeps against them give known answers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cvtstream.sources.scans import Scan, read_scans
from cvtstream.synth.realism import (
    BEV_CENTRE,
    BEV_SIZE,
    image_statistics,
    real_statistics,
    render_bev_density,
    statistic_names,
)
from tests.conftest import shared_path

# The frames of KITTI 00 in the real session, as shared/data/README.md lists them.
KITTI_FRAMES = [0, 5, 15, 52, 88, 94, 95, 198, 199, 850]


def _frames(scans: list[Scan], poses: np.ndarray) -> list[int]:
    """The KITTI frame of each scan: the pose in pose.txt its ground-truth position equals
    (the mcap numbers its scans 0..9 and carries no frame number)."""
    xyz = poses[:, [3, 7, 11]]
    out = []
    for scan in scans:
        assert scan.pose is not None
        t = scan.pose[:3, 3]
        d = np.linalg.norm(xyz - t, axis=1)
        assert d.min() < 1e-3, "a scan's pose is not in pose.txt"
        out.append(int(np.argmin(d)))
    return out


def test_real_scans_render_like_the_bevplace_pngs() -> None:
    mcap = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    seq = shared_path("data", "real", "bevplace-kitti", "00")
    scans = list(read_scans(mcap))
    frames = _frames(scans, np.loadtxt(seq / "pose.txt"))
    assert frames == KITTI_FRAMES
    ours, theirs, iou = [], [], []
    for frame, scan in zip(frames, scans, strict=True):
        image = render_bev_density(scan.points)  # KITTI: the sensor 1.73 m above the road
        png = np.asarray(Image.open(seq / "imgs" / f"{frame:06d}.png"))
        assert image.shape == png.shape == (BEV_SIZE, BEV_SIZE)
        assert image.dtype == np.uint8 and image.max() == 255
        assert set(np.unique(image)) <= set(np.unique(png)) | {0}  # the same levels
        ours.append(image)
        theirs.append(png)
        iou.append(((image > 0) & (png > 0)).sum() / ((image > 0) | (png > 0)).sum())
    a, b = image_statistics(ours)["mean"], image_statistics(theirs)["mean"]
    # Measured: 1,309 against 1,287 pixels, saturated 0.092 against 0.096 (mean of images).
    assert a["occupied pixels"] == pytest.approx(b["occupied pixels"], rel=0.10)
    assert a["value 255 (saturated)"] == pytest.approx(b["value 255 (saturated)"], abs=0.02)
    # Same place, same axes: the overlap (0.53 measured) beats two consecutive real frames'.
    assert np.mean(iou) > 0.45


def _disc(r_lo: float, r_hi: float) -> np.ndarray:
    idx = np.arange(BEV_SIZE) - BEV_CENTRE
    r = 0.4 * np.hypot(idx[:, None], idx[None, :])
    return ((r >= r_lo) & (r < r_hi)).astype(np.uint8) * 255


def test_persistence_of_identical_disjoint_and_half_shared_images() -> None:
    a = np.zeros((BEV_SIZE, BEV_SIZE), np.uint8)
    a[10:20, 10:20] = 255
    b = np.zeros_like(a)
    b[30:40, 30:40] = 100
    half = np.zeros_like(a)
    half[10:20, 15:25] = 26
    assert image_statistics([a, a, a])["per_image"]["persistence"] == [1.0, 1.0]
    assert image_statistics([a, b])["mean"]["persistence"] == 0.0
    assert image_statistics([a, half])["mean"]["persistence"] == pytest.approx(0.5)
    # Pairs straddling the internal chunks of 256 images are counted too.
    st = image_statistics([a] * 300 + [b])
    assert len(st["per_image"]["persistence"]) == 300
    assert st["mean"]["persistence"] == pytest.approx(299 / 300)


def test_radial_profile_of_a_ring() -> None:
    st = image_statistics([_disc(8.0, 14.0)])["mean"]
    assert st["occupied 8-14 m"] == 1.0
    for band in ("0-2", "2-4", "4-8", "14-20", "20-30"):
        assert st[f"occupied {band} m"] == 0.0
    assert st["occupied pixels"] == (_disc(8.0, 14.0) > 0).sum()


def test_density_histogram_and_statistic_names() -> None:
    image = np.zeros((BEV_SIZE, BEV_SIZE), np.uint8)
    image[0, :3] = 26  # three single-point pixels
    image[1, 0] = 102
    image[2, 0] = 255
    st = image_statistics([image])
    assert list(st["mean"]) == statistic_names()
    m = st["mean"]
    assert m["value 1-26"] == pytest.approx(3 / 5)
    assert m["value 27-76"] == 0.0
    assert m["value 77-153"] == pytest.approx(1 / 5)
    assert m["value 255 (saturated)"] == pytest.approx(1 / 5)
    assert st["images"] == 1 and math.isnan(m["persistence"])


def test_spectrum_shares_by_wavelength() -> None:
    stripes = np.zeros((BEV_SIZE, BEV_SIZE), np.uint8)
    stripes[:, ::2] = 255  # a period of 2 pixels, 0.8 m
    fine = image_statistics([stripes])["mean"]
    block = np.zeros_like(stripes)
    block[:, :75] = 255  # one edge: the power falls as the wavelength shortens
    coarse = image_statistics([block])["mean"]
    bands = [n for n in statistic_names() if n.startswith("power")]
    for m in (fine, coarse):
        assert sum(m[n] for n in bands) == pytest.approx(1.0)
    assert fine["power, wavelength <2 m"] > 0.99
    assert coarse["power, wavelength >8 m"] > 0.8


def test_mean_and_std_over_images() -> None:
    a = np.zeros((BEV_SIZE, BEV_SIZE), np.uint8)
    b = a.copy()
    a[:10, :10] = 255  # 100 pixels
    b[:20, :10] = 255  # 200 pixels
    st = image_statistics([a, b])
    assert st["per_image"]["occupied pixels"] == [100.0, 200.0]
    assert st["mean"]["occupied pixels"] == 150.0
    assert st["std"]["occupied pixels"] == 50.0


def test_render_keeps_what_stands_above_the_ground() -> None:
    # A wall 10 m ahead (x = 10.1, y 0.1 .. 1.9 m) from the road to 2 m, the road itself,
    # a no-return (0, 0, 0) and a point beyond the 25 m crop.
    zs = np.linspace(-1.73, 0.27, 41)
    ys = np.linspace(0.1, 1.9, 19)
    wall = np.array([(10.1, y, z) for y in ys for z in zs])
    road = np.array([(x, y, -1.73) for x in np.linspace(3, 20, 40) for y in np.linspace(-8, 8, 40)])
    extra = np.array([(0.0, 0.0, 0.0), (26.0, 0.0, 0.0)])
    points = np.vstack([wall, road, extra])
    image = render_bev_density(points, 1.73)
    rows, cols = np.nonzero(image)
    assert set(rows) == {BEV_CENTRE - 25}  # floor(10.1 / 0.4) = 25
    assert set(cols) == set(range(BEV_CENTRE - 4, BEV_CENTRE + 1))  # floor(y / 0.4) = 0..4
    assert image.max() == 255
    # Fitted ground: the same wall on a road the sensor sees tilted by 3 degrees.
    tilt = math.radians(3.0)
    rot = np.array(
        [[math.cos(tilt), 0, math.sin(tilt)], [0, 1, 0], [-math.sin(tilt), 0, math.cos(tilt)]]
    )
    ground = np.array(
        [(x, y, -1.73) for x in np.linspace(-20, 20, 80) for y in np.linspace(-20, 20, 80)]
    )
    tilted = np.vstack([wall, ground]) @ rot.T
    flat = render_bev_density(tilted, 1.73)
    fit = render_bev_density(tilted, "fit")
    assert (flat > 0).sum() > 10 * (fit > 0).sum()  # a level cut takes in the far road
    assert set(np.nonzero(fit)[0]) <= {BEV_CENTRE - 26, BEV_CENTRE - 25}
    assert render_bev_density(np.zeros((0, 4))).max() == 0
    with pytest.raises(ValueError):
        render_bev_density(points, "level")  # type: ignore[arg-type]


def test_real_statistics_reads_each_sequence_in_frame_order(tmp_path: Path) -> None:
    a = np.zeros((BEV_SIZE, BEV_SIZE), np.uint8)
    a[10:20, 10:20] = 255
    b = np.zeros_like(a)
    b[50:60, 50:60] = 255
    for seq, images in (("00", [a, a, b]), ("01", [b])):
        (tmp_path / seq / "imgs").mkdir(parents=True)
        for i, image in enumerate(images):
            Image.fromarray(image).save(tmp_path / seq / "imgs" / f"{i:06d}.png")
    (tmp_path / "no-images").mkdir()
    st = real_statistics(tmp_path)
    assert sorted(st) == ["00", "01"]
    assert st["00"]["images"] == 3
    assert st["00"]["per_image"]["persistence"] == [1.0, 0.0]
    assert st["01"]["mean"]["occupied pixels"] == 100.0

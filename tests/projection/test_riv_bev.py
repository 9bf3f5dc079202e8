"""The RIV/BEV projection: bit-exact against the released CVTNet output, its rules one by one,
and the sensor presets' rows on real scans."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from cvtstream.errors import InvalidArgumentError
from cvtstream.projection import ProjectionConfig, preset, project, project_batch, riv_bev
from tests.conftest import shared_path
from tests.projection.cases import FIXTURE_NAMES, SENSOR_PRESETS, fixture, official, oracle

NEBULA = "nebula_real_sensor_scans.mcap"


def pixel(cfg: ProjectionConfig, point: tuple[float, float, float]) -> tuple[int, int, int]:
    """(RIV row, BEV row, column) of one point by the section 2 formulas."""
    x, y, z = point
    d = math.sqrt(x * x + y * y + z * z)
    pitch = math.asin(z / d)
    fov_down = cfg.fov_down_deg / 180.0 * math.pi
    fov = abs(fov_down) + abs(cfg.fov_up_deg / 180.0 * math.pi)
    col = min(cfg.width - 1, math.floor(0.5 * (-math.atan2(y, x) / math.pi + 1.0) * cfg.width))
    row = (1.0 - (pitch + abs(fov_down)) / fov) * cfg.height
    riv_row = min(cfg.height - 1, max(0, math.floor(row)))
    bev_row = min(cfg.height - 1, math.floor(d * math.cos(pitch) / cfg.max_range * cfg.height))
    return riv_row, bev_row, col


def random_cloud(n: int, seed: int, reach: float = 90.0) -> npt.NDArray[np.float64]:
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.2, reach, n)
    az = rng.uniform(-np.pi, np.pi, n)
    el = rng.uniform(-0.6, 0.6, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)


# --- bit-exactness --------------------------------------------------------------------------


@pytest.mark.parametrize("name", FIXTURE_NAMES)
def test_official_preset_is_bit_exact_on_released_fixtures(name: str) -> None:
    points, expected = fixture(name)
    image = project(points, "official-nclt")
    assert image.dtype == np.float32
    assert image.shape == (10, 32, 900)
    assert np.array_equal(image, expected)


def test_batch_of_the_fixtures_equals_their_stack() -> None:
    pairs = [fixture(n) for n in FIXTURE_NAMES]
    batch = project_batch([p for p, _ in pairs], preset("official-nclt"))
    assert batch.shape == (4, 10, 32, 900)
    assert batch.dtype == np.float32
    assert np.array_equal(batch, np.stack([e for _, e in pairs]))


def test_reference_io_inputs_are_released_projections_and_the_turn_is_a_roll() -> None:
    io = np.load(shared_path("reference", "cvtnet_reference_io.npz"))
    inputs, names = io["inputs"], [str(n) for n in io["names"]]
    assert names[1] == "kitti00_000052" and names[4] == "kitti00_000052_yaw90"
    points, _ = fixture("kitti00_000052")
    assert np.array_equal(inputs[1], project(points, "official-nclt"))
    # Frame 52 turned by exactly 90 degrees is frame 52 shifted 225 columns to the left
    # (azimuth grows, -atan2 shrinks), and not to the right.
    assert np.array_equal(inputs[4], np.roll(inputs[1], -225, axis=-1))
    assert not np.array_equal(inputs[4], np.roll(inputs[1], 225, axis=-1))
    for i, name in enumerate(names[:4]):
        assert np.array_equal(inputs[i], fixture(name)[1])


@pytest.mark.parametrize("name", FIXTURE_NAMES)
def test_exact_quarter_turns_of_fixtures_roll_the_released_image(name: str) -> None:
    points, expected = fixture(name)
    turned = points.copy()
    for k in (1, 2, 3):
        turned = np.concatenate([-turned[:, 1:2], turned[:, 0:1], turned[:, 2:]], axis=1)
        assert np.array_equal(project(turned, "official-nclt"), np.roll(expected, -225 * k, -1))


@pytest.mark.parametrize("name", [*sorted(SENSOR_PRESETS), "hdl64e", "official-nclt"])
def test_every_preset_matches_the_oracle_on_a_random_cloud(name: str) -> None:
    cloud = random_cloud(20_000, seed=len(name))
    assert np.array_equal(project(cloud, name), oracle(cloud, preset(name)))


def test_float32_and_float64_inputs_and_extra_columns_agree() -> None:
    points, expected = fixture("kitti00_000052")  # float32 [N, 4]
    assert points.dtype == np.float32 and points.shape[1] == 4
    assert np.array_equal(project(points.astype(np.float64), "official-nclt"), expected)
    assert np.array_equal(project(np.ascontiguousarray(points[:, :3]), "official-nclt"), expected)
    assert np.array_equal(project(np.asfortranarray(points), "official-nclt"), expected)


def test_chunking_does_not_change_the_image(monkeypatch: pytest.MonkeyPatch) -> None:
    points, expected = fixture("kitti00_004501")
    monkeypatch.setattr(riv_bev, "CHUNK_POINTS", 1000)
    assert np.array_equal(project(points, "official-nclt"), expected)
    assert np.array_equal(project_batch([points[:5], points], "official-nclt")[1], expected)


def test_bev_rows_on_row_borders_match_the_released_arithmetic() -> None:
    # hypot(x, y) is used first for the BEV row; points within rounding of a row border must be
    # recomputed as d * cos(asin(z / d)). Put many points right on the borders (k * 60/32 m).
    rng = np.random.default_rng(7)
    n = 40_000
    k = rng.integers(1, 32, n)
    r = k * (60.0 / 32.0) + rng.choice([0.0, 1e-15, -1e-15, 3e-15, -3e-15], n) * k
    az = rng.uniform(-np.pi, np.pi, n)
    z = rng.uniform(-3.9, 11.9, n)
    cloud = np.stack([r * np.cos(az), r * np.sin(az), z], 1)
    cfg = preset("official-nclt")
    image = project(cloud, cfg)
    assert np.array_equal(image, oracle(cloud, cfg))
    # The cloud really does probe the borders: the two formulas disagree on some rows.
    d = np.linalg.norm(cloud, 2, axis=1)
    exact = np.floor(d * np.cos(np.arcsin(z / d)) / 60.0 * 32)
    quick = np.floor(np.hypot(cloud[:, 0], cloud[:, 1]) / 60.0 * 32)
    assert np.count_nonzero(exact != quick) > 100


# --- the rules, one at a time ---------------------------------------------------------------


def test_empty_cloud_gives_empty_images() -> None:
    image = project(np.zeros((0, 3)), "official-nclt")
    assert image.shape == (10, 32, 900)
    assert np.all(image[:5] == -1.0)
    assert np.all(image[5:] == 0.0)
    assert project_batch([], "official-nclt").shape == (0, 10, 32, 900)


def test_points_at_the_origin_or_not_finite_are_dropped() -> None:
    cloud = np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 1.0], [np.inf, 0.0, 0.0], [1.0, 2.0, -np.inf]])
    image = project(cloud, "official-nclt")
    assert np.all(image[:5] == -1.0) and np.all(image[5:] == 0.0)
    good = random_cloud(500, seed=3, reach=50.0)
    with_bad = np.concatenate([cloud[:2], good, cloud[2:]])
    assert np.array_equal(project(with_bad, "official-nclt"), project(good, "official-nclt"))


def test_range_band_bounds_are_strict() -> None:
    cfg = preset("official-nclt")
    for d, riv_channels in (
        (15.0, {0}),
        (14.5, {0, 1}),
        (45.0, {0}),
        (59.9, {0, 4}),
        (60.0, set()),
    ):
        image = project(np.array([[d, 0.0, 0.0]]), cfg)
        riv_row, _, col = pixel(cfg, (d, 0.0, 0.0))
        got = {c for c in range(5) if image[c, riv_row, col] != -1.0}
        assert got == riv_channels, d
        assert np.count_nonzero(image[:5] != -1.0) == len(riv_channels)
        if riv_channels:
            assert image[0, riv_row, col] == np.float32(d)


def test_height_band_bounds_are_strict() -> None:
    cfg = preset("official-nclt")
    for z, bev_channels in ((0.0, {5}), (4.0, {5}), (-4.0, set()), (12.0, set()), (2.5, {5, 7})):
        point = (10.0, 3.0, z)
        image = project(np.array([point]), cfg)
        _, bev_row, col = pixel(cfg, point)
        got = {c for c in range(5, 10) if image[c, bev_row, col] != 0.0}
        assert got == bev_channels, z
        assert np.count_nonzero(image[5:]) == len(bev_channels)
        for c in got:
            assert image[c, bev_row, col] == np.float32(z + 2.0)


def test_bev_needs_range_below_max_range() -> None:
    image = project(np.array([[59.0, 0.0, 12.5], [59.0, 0.0, 11.0]]), "official-nclt")
    # d of the first is above 60 (and z above the bands); the second is at d = 60.02 > 60.
    assert math.hypot(59.0, 11.0) > 60.0
    assert np.count_nonzero(image[5:]) == 0
    image = project(np.array([[58.0, 0.0, 11.0]]), "official-nclt")
    assert np.count_nonzero(image[5:]) == 2  # all-heights and (8, 12)


def test_nearest_point_wins_in_riv_and_highest_in_bev() -> None:
    cfg = preset("official-nclt")
    near, far = (10.0, 0.0, 0.5), (20.0, 0.0, 1.0)  # one ray: same RIV pixel
    assert pixel(cfg, near)[0::2] == pixel(cfg, far)[0::2]
    for order in ((near, far), (far, near)):
        image = project(np.array(order), cfg)
        row, _, col = pixel(cfg, near)
        assert image[0, row, col] == np.float32(math.sqrt(10.0 * 10.0 + 0.5 * 0.5))
        assert np.count_nonzero(image[0] != -1.0) == 1
    low, high = (10.0, 0.0, 0.5), (10.0, 0.0, 1.5)  # same BEV pixel (row 5)
    assert pixel(cfg, low)[1:] == pixel(cfg, high)[1:]
    for order in ((low, high), (high, low)):
        image = project(np.array(order), cfg)
        _, row, col = pixel(cfg, low)
        assert image[5, row, col] == np.float32(3.5)
        assert image[6, row, col] == 0.0 and image[7, row, col] == np.float32(3.5)


def test_bev_keeps_values_below_zero() -> None:
    # z + 2 < 0 for z in (-4, -2): a max-scatter started at the empty value 0 would lose it.
    cfg = preset("official-nclt")
    point = (10.0, -4.0, -3.0)
    image = project(np.array([point]), cfg)
    _, row, col = pixel(cfg, point)
    assert image[5, row, col] == np.float32(-1.0)
    assert image[6, row, col] == np.float32(-1.0)


def test_column_and_rows_follow_the_formulas() -> None:
    cfg = preset("official-nclt")
    for point in random_cloud(50, seed=5, reach=55.0):
        image = project(point[None, :], cfg)
        riv_row, bev_row, col = pixel(cfg, (float(point[0]), float(point[1]), float(point[2])))
        assert np.flatnonzero(image[0] != -1.0).tolist() == [riv_row * 900 + col]
        if -4.0 < point[2] < 12.0:
            assert np.flatnonzero(image[5]).tolist() == [bev_row * 900 + col]
    # +x is the middle column, +y (left) a quarter to the left of it, -y a quarter to the right.
    for point, col in (((5.0, 0.0, 0.0), 450), ((0.0, 5.0, 0.0), 225), ((0.0, -5.0, 0.0), 675)):
        assert pixel(cfg, point)[2] == col
        assert np.flatnonzero(project(np.array([point]), cfg)[0] != -1.0) % 900 == col


def _column_centre_cloud(cfg: ProjectionConfig, n: int, seed: int) -> npt.NDArray[np.float64]:
    """Points at the centre of a column and of a RIV row, far from every band edge."""
    rng = np.random.default_rng(seed)
    col = rng.integers(0, cfg.width, n)
    row = rng.integers(0, cfg.height, n)
    az = math.pi * (1.0 - (2.0 * col + 1.0) / cfg.width)
    fov_down = math.radians(cfg.fov_down_deg)
    fov = math.radians(cfg.fov_up_deg) - fov_down
    el = fov_down + (1.0 - (row + 0.5) / cfg.height) * fov
    r = rng.choice([5.3, 17.1, 22.6, 38.2, 51.7], n) + rng.uniform(-0.5, 0.5, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)


@pytest.mark.parametrize("name", ["official-nclt", "hdl64e", "vlp16"])
@pytest.mark.parametrize("k", [1, 7, 100, 225, 449, 450, 899, -3])
def test_yaw_turn_by_whole_columns_shifts_both_views(name: str, k: int) -> None:
    cfg = preset(name)
    cloud = _column_centre_cloud(cfg, 3000, seed=k % 97)
    angle = 2.0 * math.pi * k / cfg.width
    c, s = math.cos(angle), math.sin(angle)
    turned = cloud.copy()
    turned[:, 0] = c * cloud[:, 0] - s * cloud[:, 1]
    turned[:, 1] = s * cloud[:, 0] + c * cloud[:, 1]
    before, after = project(cloud, cfg), project(turned, cfg)
    assert np.count_nonzero(before[0] != -1.0) > 1000
    assert np.count_nonzero(before[cfg.riv_channels]) > 500
    # Values are d and z + offset, which a turn changes by an ulp at most: compare the pixels
    # hit exactly and the values to float32 precision.
    rolled = np.roll(before, -k, axis=-1)
    assert np.array_equal(after[: cfg.riv_channels] == -1.0, rolled[: cfg.riv_channels] == -1.0)
    assert np.array_equal(after[cfg.riv_channels :] == 0.0, rolled[cfg.riv_channels :] == 0.0)
    np.testing.assert_allclose(after, rolled, rtol=1e-6, atol=0)


def test_include_all_layers_off_drops_the_two_all_channels() -> None:
    points, expected = fixture("kitti00_000088")
    cfg = official(include_all_layers=False)
    assert cfg.channels == 8 and cfg.riv_channels == 4 and cfg.bev_channels == 4
    image = project(points, cfg)
    assert np.array_equal(image, np.concatenate([expected[1:5], expected[6:10]]))


@pytest.mark.parametrize(
    "changes",
    [
        {"range_bands": (0.0, 20.0, 40.0, 90.0)},  # last band past max_range
        {"range_bands": (2.0, 15.0, 30.0, 45.0)},  # bands leave gaps in (0, max_range)
        {"range_bands": (0.0, 60.0), "height_bands": (-1.0, 1.0)},  # one band each
        {"height": 64, "width": 1024, "fov_up_deg": 3.0, "fov_down_deg": -25.0},
        {"max_range": 45.5, "bev_height_offset": 1.73},
    ],
)
def test_other_configs_match_the_oracle(changes: dict[str, Any]) -> None:
    cfg = official(**changes)
    cloud = random_cloud(20_000, seed=1)
    cloud = np.concatenate([cloud, [[15.0, 0, 0], [20.0, 0, 0], [2.0, 0, 0], [0, 45.0, 0]]])
    assert np.array_equal(project(cloud, cfg), oracle(cloud, cfg))


def test_fov_wholly_above_the_horizon_uses_the_signed_form() -> None:
    cfg = official(fov_up_deg=40.0, fov_down_deg=8.0)  # e.g. a tilted sensor
    for el_deg, row in ((39.5, 0), (8.5, 31), (24.5, 15), (20.5, 19)):
        el = math.radians(el_deg)
        point = np.array([[10 * math.cos(el), 0.0, 10 * math.sin(el)]])
        image = project(point, cfg)
        assert np.flatnonzero(image[0] != -1.0).tolist() == [row * 900 + 450], el_deg


@pytest.mark.parametrize(
    "points",
    [
        np.zeros(3),
        np.zeros((5, 2)),
        np.zeros((5, 3), dtype=np.int32),
        np.zeros((5, 3), dtype=np.float16),
        [[1.0, 2.0, 3.0]],
    ],
)
def test_bad_point_arrays_raise_invalid_argument(points: Any) -> None:
    with pytest.raises(InvalidArgumentError):
        project(points, "official-nclt")
    with pytest.raises(InvalidArgumentError):
        project_batch([np.zeros((2, 3)), points], "official-nclt")


def test_bad_config_argument_raises_invalid_argument() -> None:
    with pytest.raises(InvalidArgumentError):
        project(np.zeros((1, 3)), {"fov_up_deg": 3})  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError):
        project_batch(np.zeros((4, 3)), "official-nclt")  # type: ignore[arg-type]


# --- real sensors -------------------------------------------------------------------------------


def _nebula(topic: str) -> npt.NDArray[np.float32]:
    from cvtstream.sources.scans import read_scans

    scans = list(read_scans(shared_path("data", "real", NEBULA), topic=topic))
    assert len(scans) == 1
    return scans[0].points


def _rows(image: npt.NDArray[np.float32]) -> npt.NDArray[np.intp]:
    """Pixels hit per row of the all-points RIV channel."""
    counts: npt.NDArray[np.intp] = np.count_nonzero(image[0] != -1.0, axis=1)
    return counts


def _elevations(points: npt.NDArray[Any], cfg: ProjectionConfig) -> tuple[Any, Any]:
    """Elevation (degrees) and RIV row of every point of the all-points channel."""
    xyz = points[:, :3].astype(np.float64)
    d = np.linalg.norm(xyz, axis=1)
    keep = (d > 0) & (d < cfg.max_range)
    el = np.degrees(np.arcsin(xyz[keep, 2] / d[keep]))
    span = cfg.fov_up_deg - cfg.fov_down_deg
    row = np.clip(np.floor((cfg.fov_up_deg - el) / span * cfg.height), 0, cfg.height - 1)
    return el, row


def test_vlp16_preset_gives_each_beam_its_own_row() -> None:
    points = _nebula("/velodyne/vlp16/points")
    cfg = preset("vlp16")
    el, row = _elevations(points, cfg)
    assert el.min() >= cfg.fov_down_deg and el.max() <= cfg.fov_up_deg + 0.01
    beams = np.unique(np.round(el))  # this driver's points sit exactly on the beam angles
    rows = _rows(project(points, cfg))
    assert 14 <= len(beams) <= 16
    assert np.count_nonzero(rows) == len(beams)  # one row per beam, no two beams share one
    for r in np.flatnonzero(rows):
        assert np.ptp(el[row == r]) < 1.0  # beams are 2 degrees apart
    assert rows[0] > 0 and np.flatnonzero(rows)[-1] >= 27  # +15 at the top, -13 near the bottom
    # The released mirror image squeezes the same beams into the lower half.
    official_rows = _rows(project(points, "official-nclt"))
    assert np.flatnonzero(official_rows)[0] >= 12 and official_rows[31] > 0


def test_xt32_preset_fills_every_row_with_one_beam() -> None:
    points = _nebula("/hesai/xt32/points")
    cfg = preset("hesai-xt32")
    el, row = _elevations(points, cfg)
    assert el.min() >= cfg.fov_down_deg - 0.05 and el.max() <= cfg.fov_up_deg
    rows = _rows(project(points, cfg))
    assert np.all(rows >= 100)  # all 32 rows
    for r in range(32):
        assert np.ptp(el[row == r]) < 0.5  # channels are 1 degree apart
    assert np.count_nonzero(_rows(project(points, "official-nclt"))) <= 20


def test_pandar64_preset_spans_the_image_height() -> None:
    points = _nebula("/hesai/64/points")
    cfg = preset("hesai-pandar64")
    el, _ = _elevations(points, cfg)
    assert el.min() >= cfg.fov_down_deg and el.max() <= cfg.fov_up_deg
    rows = _rows(project(points, cfg))
    assert rows[0] > 0 and rows[31] > 0  # +15 and -25 degree beams at the two edges
    assert np.count_nonzero(rows) >= 20  # beams are sparse below -6 deg: some rows stay empty
    assert np.count_nonzero(_rows(project(points, "official-nclt"))) <= 16


def test_official_preset_on_kitti_packs_the_lower_beams_into_the_last_row() -> None:
    points, _ = fixture("kitti00_000052")
    _, row = _elevations(points, preset("official-nclt"))
    share = np.bincount(row.astype(np.intp), minlength=32) / len(row)
    assert share[31] > 0.4  # every beam below -10.67 degrees
    rows = _rows(project(points, "official-nclt"))
    assert rows[31] == 900 and np.all(rows[:20] == 0)  # rows for +10.67..+30.67 never fill
    _, row = _elevations(points, preset("hdl64e"))
    share = np.bincount(row.astype(np.intp), minlength=32) / len(row)
    assert share.max() < 0.15 and share[31] < 0.01
    assert np.all(_rows(project(points, "hdl64e")) > 100)


def test_official_preset_fits_the_nclt_scan_it_was_made_for() -> None:
    # NCLT after the released z flip: beams from +30.6 to -10.9 deg (seen from the sensor),
    # so the released FOV fits and nothing is clamped into the bottom rows.
    points, _ = fixture("nclt_2012-01-15_1326652795280148")
    rows = _rows(project(points, "official-nclt"))
    assert np.all(rows[:27] > 50) and np.all(rows[28:] == 0)

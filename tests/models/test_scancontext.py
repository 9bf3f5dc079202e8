"""Scan Context as published: the image kept whole, its ring key, and the column-shift distance
checked against the paper's definitions (tests/scancontext_reference.py) on real KITTI scans."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvtstream.errors import InvalidArgumentError
from cvtstream.models import PlaceModel, ScanContextModel
from cvtstream.models.scancontext import (
    column_shift_distance,
    ring_key,
    search_radius,
    sector_key,
    shift_to_yaw,
)
from cvtstream.projection import scan_context
from cvtstream.sources.scans import read_scans
from tests import scancontext_reference as ref
from tests.conftest import shared_path
from tests.tolerances import reordered_sum_atol

#: The distance averages up to 60 cosines of 20 values each: rounding of float32 sums.
DIST_ATOL = reordered_sum_atol(np.float32, 60 * 20 * 2)


def _image(scan_points: np.ndarray) -> np.ndarray:
    return scan_context(scan_points)[0]


def test_the_descriptor_is_the_image_row_major() -> None:
    model = ScanContextModel()
    assert isinstance(model, PlaceModel)
    assert (model.name, model.dim, model.input_shape) == ("scancontext", 1200, (1, 20, 60))
    images = np.random.default_rng(0).uniform(0, 8, (3, 1, 20, 60)).astype(np.float32)
    out = model.embed(images)
    assert out.shape == (3, 1200) and out.dtype == np.float32
    assert out[0, 4 * 60 + 7] == images[0, 0, 4, 7]  # ring r, sector s is element r * 60 + s
    assert model.metadata["retrieval"] == {
        "method": "scancontext", "key": "ring", "distance": "column-shift cosine",
        "rings": 20, "sectors": 60,
    }  # fmt: skip
    np.testing.assert_allclose(ring_key(out), images[:, 0].mean(axis=2), rtol=1e-6)
    np.testing.assert_allclose(sector_key(out), images[:, 0].mean(axis=1), rtol=1e-6)


@pytest.mark.parametrize("shape", [(20, 60), (1, 20, 60), (2, 1, 60, 20), (2, 3, 20, 60)])
def test_shape_is_checked(shape: tuple[int, ...]) -> None:
    with pytest.raises(InvalidArgumentError, match=r"\[B, 1, 20, 60\]"):
        ScanContextModel().embed(np.zeros(shape, np.float32))


@pytest.mark.parametrize("shifts", ["all", "sector-key"])
def test_batched_distance_is_the_paper_s_on_random_images(shifts: str) -> None:
    rng = np.random.default_rng(3)
    images = rng.uniform(0, 6, (4, 5, 20, 60)).astype(np.float32)
    images[rng.uniform(size=images.shape) < 0.4] = 0.0  # empty bins
    images[0, 1, :, 10:25] = 0.0  # empty sectors
    images[1, 2] = 0.0  # an empty scan shares no column: distance 1
    queries = rng.uniform(0, 6, (4, 20, 60)).astype(np.float32)
    queries[2, :, 40:] = 0.0
    got_d, got_n = column_shift_distance(queries.reshape(4, -1), images.reshape(4, 5, -1),
                                         shifts=shifts)  # type: ignore[arg-type]  # fmt: skip
    for q in range(4):
        for m in range(5):
            allowed = None if shifts == "all" else ref.sector_key_shifts(queries[q], images[q, m])
            d, _ = ref.shift_distance(queries[q], images[q, m], allowed)
            assert got_d[q, m] == pytest.approx(d, abs=DIST_ATOL)
            # the shift is the reference's unless another ties it within rounding
            alt = ref.column_distance(np.roll(queries[q], int(got_n[q, m]), axis=1), images[q, m])
            assert alt == pytest.approx(d, abs=DIST_ATOL)
    assert got_d[1, 2] == 1.0


@pytest.mark.parametrize("sectors", [7, 64, 65, 130])
def test_any_sector_count_is_the_paper_s_distance(sectors: int) -> None:
    """Odd counts (no Nyquist term) and more sectors than one 64-bit word of filled columns."""
    rng = np.random.default_rng(sectors)
    images = rng.uniform(0, 6, (3, 4, 5, sectors)).astype(np.float32)
    images[rng.uniform(size=images.shape) < 0.5] = 0.0
    queries = rng.uniform(0, 6, (3, 5, sectors)).astype(np.float32)
    queries[1, :, sectors // 2 :] = 0.0
    got_d, got_n = column_shift_distance(queries.reshape(3, -1), images.reshape(3, 4, -1),
                                         sectors=sectors)  # fmt: skip
    for q in range(3):
        for m in range(4):
            d, _ = ref.shift_distance(queries[q], images[q, m])
            assert got_d[q, m] == pytest.approx(d, abs=DIST_ATOL)
            alt = ref.column_distance(np.roll(queries[q], int(got_n[q, m]), axis=1), images[q, m])
            assert alt == pytest.approx(d, abs=DIST_ATOL)


@pytest.mark.parametrize(("ratio", "radius"), [(0.05, 2), (0.1, 3), (0.15, 5), (0.35, 11),
                                               (0.55, 17), (0.9, 27)])  # fmt: skip
def test_the_search_window_rounds_as_the_release_s_cpp(ratio: float, radius: int) -> None:
    # SEARCH_RADIUS = round(0.5 * SEARCH_RATIO * cols): C++ takes 4.5 to 5, Python's round to 4
    assert search_radius(ratio) == radius
    rng = np.random.default_rng(11)
    image = rng.uniform(0.5, 5, (20, 60))
    # the query's columns are the candidate's `radius` columns on, each scaled to the mean of
    # the candidate's own column there: the sector keys align at shift 0 and the column shapes
    # (which the cosine sees, whatever their scale) only at `radius` away, the window's edge
    moved = np.roll(image, radius, axis=1)
    query = (moved * image.mean(axis=0) / moved.mean(axis=0)).astype(np.float32)
    image = image.astype(np.float32)
    allowed = ref.sector_key_shifts(query, image, ratio)
    assert 0 in allowed and len(allowed) == 2 * radius + 1
    got_d, got_n = column_shift_distance(query.reshape(1, -1), image.reshape(1, 1, -1),
                                         shifts="sector-key", search_ratio=ratio)  # fmt: skip
    assert got_d[0, 0] == pytest.approx(0.0, abs=DIST_ATOL)
    assert int(got_n[0, 0]) == 60 - radius  # query column j is the candidate's j + radius
    want = ref.shift_distance(query, image, allowed)
    assert want == pytest.approx((0.0, 60 - radius), abs=DIST_ATOL)


def test_a_turned_scan_is_found_at_its_shift() -> None:
    rng = np.random.default_rng(5)
    image = rng.uniform(0, 5, (20, 60)).astype(np.float32)
    # the query sees at column j what the candidate saw at column j + 7
    d, n = column_shift_distance(np.roll(image, -7, axis=1).reshape(1, -1),
                                 image.reshape(1, 1, -1))  # fmt: skip
    assert d[0, 0] == pytest.approx(0.0, abs=DIST_ATOL) and int(n[0, 0]) == 7
    assert shift_to_yaw(n)[0, 0] == pytest.approx(42.0)
    assert ref.shift_distance(np.roll(image, -7, axis=1), image)[1] == 7


def _frames(name: str) -> list[np.ndarray]:
    return [_image(s.points) for s in read_scans(shared_path("data", "real", f"{name}.mcap"))]


def test_kitti_00_frame_4501_against_frame_52_as_the_paper_defines_it() -> None:
    session_a = _frames("kitti00_sessionA_first_pass")  # frames 0, 5, 15, 52, 88, ...
    (query,) = _frames("kitti00_sessionB_revisit")  # frame 4501, 3 m from frame 52
    want, _ = ref.shift_distance(query, session_a[3])
    got, _ = column_shift_distance(query.reshape(1, -1), session_a[3].reshape(1, 1, -1))
    assert got[0, 0] == pytest.approx(want, abs=DIST_ATOL)
    assert 0.1 < want < 0.4  # a true revisit: far below the unrelated frames' ~0.5
    row, _, _ = ref.retrieve(query, session_a)
    all_d, _ = column_shift_distance(query.reshape(1, -1), np.stack(session_a).reshape(1, 10, -1))
    assert row == 3 and int(np.argmin(all_d[0])) == 3


def _heading(pose: np.ndarray) -> float:
    return math.degrees(math.atan2(pose[1, 0], pose[0, 0]))


def test_kitti_08_reverse_pair_recovers_its_turn_within_a_sector() -> None:
    real = shared_path("data", "real")
    (a,) = read_scans(real / "kitti08_sessionA.mcap")  # frame 720
    (b,) = read_scans(real / "kitti08_sessionB_reverse_revisit.mcap")  # frame 1500
    assert a.pose is not None and b.pose is not None
    truth = (_heading(b.pose) - _heading(a.pose) + 180.0) % 360.0 - 180.0  # about -150
    qa, qb = _image(a.points), _image(b.points)
    want_d, want_n = ref.shift_distance(qb, qa)
    got_d, got_n = column_shift_distance(qb.reshape(1, -1), qa.reshape(1, 1, -1))
    assert got_d[0, 0] == pytest.approx(want_d, abs=DIST_ATOL) and int(got_n[0, 0]) == want_n
    yaw = float(shift_to_yaw(got_n)[0, 0])
    assert abs(truth) > 140
    assert abs((yaw - truth + 180.0) % 360.0 - 180.0) <= 6.0  # one sector
    fast_d, fast_n = column_shift_distance(qb.reshape(1, -1), qa.reshape(1, 1, -1),
                                           shifts="sector-key")  # fmt: skip
    allowed = ref.sector_key_shifts(qb, qa)
    assert (fast_d[0, 0], int(fast_n[0, 0])) == pytest.approx(ref.shift_distance(qb, qa, allowed),
                                                             abs=DIST_ATOL)  # fmt: skip


def test_importing_models_does_not_need_torch_for_scan_context() -> None:
    import subprocess
    import sys

    code = (
        "import sys; from cvtstream.models import ScanContextModel; import numpy as np; "
        "ScanContextModel().embed(np.ones((1, 1, 20, 60), np.float32)); "
        "print('torch' in sys.modules)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"

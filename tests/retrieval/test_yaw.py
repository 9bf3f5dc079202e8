"""Relative yaw from the polar grids: the column shift that aligns them, one by one or batched."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cvtstream.indexing.spec import IndexSpec
from cvtstream.retrieval import estimate_yaw, load_sessions, match_yaw
from cvtstream.retrieval.yaw import spectra
from tests.conftest import shared_path


@pytest.mark.parametrize("columns", [360, 900])
def test_yaw_is_the_column_shift_that_aligns_two_grids(columns: int) -> None:
    rng = np.random.default_rng(columns)
    grid = rng.integers(0, 255, (8, columns)).astype(np.uint8)
    shifts = [0, 1, 37, columns // 2, columns - 5]
    # A sensor turned by +theta sees at column a what it saw at a + theta.
    turned = np.stack([np.roll(grid, -s, axis=1) for s in shifts])
    got = [estimate_yaw(t, grid[None])[0] for t in turned]
    want = [((s * 360 / columns + 180) % 360) - 180 for s in shifts]
    np.testing.assert_allclose(got, [w if w != -180 else 180 for w in want], atol=1e-9)


@pytest.mark.parametrize("descriptor", ["scancontext", "cvtnet"])
def test_a_turned_real_scan_gives_its_turn_back(descriptor: str) -> None:
    from cvtstream.sources.scans import read_scans

    kitti = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    scan = next(iter(read_scans(kitti)))
    weights = "random" if descriptor == "cvtnet" else None
    embedding = IndexSpec(descriptor=descriptor, weights=weights, preset="hdl64e",
                          precision="fp32").load()  # fmt: skip
    for degrees in (37.0, -120.0, 179.0):
        a = np.radians(degrees)
        turn = np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]])
        turned = scan.points.copy()  # the sensor turned by +a: points turn by -a
        turned[:, :3] = scan.points[:, :3] @ turn.T
        clouds = [scan.points, turned]
        sigs = embedding.embed_with_signatures(clouds)[1].reshape(2, 8, -1)
        yaw = estimate_yaw(sigs[1], sigs[:1])[0]
        step = 360 / sigs.shape[-1]
        assert abs(((yaw - degrees) + 180) % 360 - 180) <= step + 0.01, (degrees, yaw)


def test_the_reverse_session_s_yaw_is_half_a_turn_within_a_few_degrees(
    context_index: Path, small_fleet: Path
) -> None:
    """Scans of the reverse session against the base scan nearest to them (the same place,
    driven the other way, one lane over, cars moved): the signatures the index keeps give
    their relative yaw to a few degrees."""
    from cvtstream.sources.scans import read_scans

    heading = {
        (scan.session, scan.seq): math.degrees(math.atan2(scan.pose[1, 0], scan.pose[0, 0]))
        for scan in read_scans(small_fleet)
        if scan.pose is not None
    }
    base, rev = load_sessions(context_index, ["00-base", "01-reverse"])
    assert base.signatures is not None and rev.signatures is not None
    errors = []
    for i in range(len(rev)):
        j = int(np.argmin(np.linalg.norm(base.position - rev.position[i], axis=1)))
        yaw = estimate_yaw(rev.signatures[i], base.signatures[j][None])[0]
        truth = heading[("01-reverse", int(rev.seq[i]))] - heading[("00-base", int(base.seq[j]))]
        errors.append(abs(((yaw - truth) + 180) % 360 - 180))
    assert np.median(errors) <= 3.0 and np.mean(np.array(errors) <= 5.0) >= 0.9


def test_batched_yaw_is_each_match_s_own_estimate() -> None:
    rng = np.random.default_rng(3)
    signatures = rng.integers(0, 255, (40, 8, 360)).astype(np.uint8)
    queries = np.stack([np.roll(signatures[i], -7 * i, axis=1) for i in range(5)])
    ids = rng.integers(0, 40, (5, 6)).astype(np.int64)
    ids[:, 0] = np.arange(5)  # each query's own grid, turned: its turn comes back
    ids[2, 4:] = -1  # fewer results than asked: no yaw
    got = match_yaw(spectra(queries), signatures, ids)
    for q in range(5):
        for r in range(6):
            if ids[q, r] < 0:
                assert np.isnan(got[q, r])
            else:
                want = estimate_yaw(queries[q], signatures[ids[q, r]][None])[0]
                assert got[q, r] == pytest.approx(want)
    np.testing.assert_allclose(got[:, 0], [((7 * i + 180) % 360) - 180 for i in range(5)])

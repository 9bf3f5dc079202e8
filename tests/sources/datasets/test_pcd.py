"""PCD reader and importer: ascii and binary layouts, real driver PCDs, times from names."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cvtstream.errors import SourceError
from cvtstream.sources.datasets import convert, pcd
from cvtstream.sources.datasets.pcd import read_pcd, stamp_from_stem
from tests.conftest import DATA, read_session

NEBULA = DATA / "real" / "nebula-pcd"
NEBULA_FILES = sorted(NEBULA.glob("*.pcd")) if NEBULA.is_dir() else []

# x y z ring(u2) normal(3 x f8) intensity(u1) time(f8): mixed sizes, a COUNT 3 field, and
# intensity away from xyz so column bookkeeping matters
FIELDS = [("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1), ("ring", "U", 2, 1)]
FIELDS += [("normal", "F", 8, 3), ("intensity", "U", 1, 1), ("t", "F", 8, 1)]
NP_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2"}


def header(n: int, data: str, fields: list[tuple[str, str, int, int]] = FIELDS) -> str:
    return (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in fields)}\n"
        f"SIZE {' '.join(str(f[2]) for f in fields)}\n"
        f"TYPE {' '.join(f[1] for f in fields)}\n"
        f"COUNT {' '.join(str(f[3]) for f in fields)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )


def sample_records(n: int) -> np.ndarray:
    dtype = np.dtype(
        [
            (name, NP_TYPES[(t, s)], (c,)) if c > 1 else (name, NP_TYPES[(t, s)])
            for name, t, s, c in FIELDS
        ]
    )
    rng = np.random.default_rng(3)
    rec = np.zeros(n, dtype=dtype)
    for a in "xyz":
        rec[a] = rng.normal(0, 30, n).astype(np.float32)
    rec["intensity"] = rng.integers(0, 256, n)
    rec["ring"] = rng.integers(0, 128, n)
    rec["normal"] = rng.normal(size=(n, 3))
    rec["t"] = rng.random(n)
    return rec


def expected_xyzi(rec: np.ndarray) -> np.ndarray:
    return np.stack([rec["x"], rec["y"], rec["z"], rec["intensity"].astype(np.float32)], axis=1)


def write_binary(path: Path, rec: np.ndarray) -> None:
    path.write_bytes(header(len(rec), "binary").encode() + rec.tobytes())


def write_ascii(path: Path, rec: np.ndarray) -> None:
    rows = []
    for r in rec:
        vals: list[str] = []
        for name, kind, _, count in FIELDS:
            items = r[name] if count > 1 else [r[name]]
            vals += [repr(float(v)) if kind == "F" else str(int(v)) for v in items]
        rows.append(" ".join(vals))
    path.write_text(header(len(rec), "ascii") + "\n".join(rows) + "\n")


@pytest.mark.parametrize("writer", [write_binary, write_ascii], ids=["binary", "ascii"])
def test_written_pcd_reads_back(tmp_path: Path, writer: Any) -> None:
    rec = sample_records(257)
    path = tmp_path / "scan.pcd"
    writer(path, rec)
    got = read_pcd(path)
    assert got.dtype == np.float32 and got.shape == (257, 4)
    np.testing.assert_array_equal(got, expected_xyzi(rec))


def test_xyz_only_and_nan_points(tmp_path: Path) -> None:
    fields = [("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1)]
    path = tmp_path / "a.pcd"
    path.write_text(header(3, "ascii", fields) + "1 2 3\nnan nan nan\n-4.5 5e-3 6\n")
    got = read_pcd(path)
    assert got.shape == (3, 3)
    np.testing.assert_array_equal(got[[0, 2]], np.array([[1, 2, 3], [-4.5, 0.005, 6]], np.float32))
    assert np.isnan(got[1]).all()
    res = convert("pcd", tmp_path, tmp_path / "s.mcap")
    ((_, msg),) = read_session(tmp_path / "s.mcap")["/points"]
    assert res.scans == 1 and msg.width == 2 and msg.is_dense


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (b"VERSION 0.7\nFIELDS x y z\n", "no DATA line"),
        (b"FIELDS x y\nSIZE 4 4\nTYPE F F\nWIDTH 1\nDATA ascii\n1 2\n", "no z field"),
        (b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nDATA ascii\n1 2 3\n", "SIZE has 2"),
        (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F Q\nWIDTH 1\nDATA ascii\n1 2 3\n", "TYPE Q"),
        (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nDATA ascii\n1 2 3\n", "3 values"),
        (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nDATA ascii\n1 b 3\n", "not a number"),
        (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nDATA binary\n" + b"\0" * 20, "truncated"),
        (
            b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nDATA binary_compressed\n",
            "not supported",
        ),
        (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH x\nDATA ascii\n", "WIDTH x"),
        (b"\x89\xff\x00garbage\n", "non-text"),
    ],
)
def test_bad_pcd_names_file_and_problem(tmp_path: Path, text: bytes, match: str) -> None:
    path = tmp_path / "bad.pcd"
    path.write_bytes(text)
    with pytest.raises(SourceError, match=match) as info:
        read_pcd(path)
    assert info.value.path == str(path)


def test_stamp_units_from_stems() -> None:
    assert stamp_from_stem("1317354000123456789") == 1317354000123456789
    assert stamp_from_stem("1326652795280148") == 1326652795280148000
    assert stamp_from_stem("1326652795280") == 1326652795280000000
    assert stamp_from_stem("1326652795") == 1326652795000000000
    assert stamp_from_stem("12") == 12_000_000_000
    assert stamp_from_stem("scan_12") is None


def test_folder_times_from_names_and_bad_files_skipped(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rec = sample_records(5)
    for stem in ("1700000000200000", "1700000000100000", "1700000000300000"):
        write_binary(tmp_path / f"{stem}.pcd", rec)
    (tmp_path / "1700000000250000.pcd").write_bytes(b"FIELDS x\n")
    (tmp_path / "poses.tum").write_text("1700000000.1 0 0 0 0 0 0 1\n1700000000.2 2 0 0 0 0 0 1\n")
    with caplog.at_level(logging.WARNING, logger="cvtstream.sources.datasets.pcd"):
        res = convert("pcd", tmp_path, tmp_path / "s.mcap", poses=tmp_path / "poses.tum")
    assert (res.scans, res.with_pose, res.without_pose, res.skipped) == (3, 2, 1, 1)
    assert "1700000000250000.pcd: unparsable PCD header" in caplog.text
    s = read_session(tmp_path / "s.mcap")
    assert [t for t, _ in s["/points"]] == [
        1700000000100000000,
        1700000000200000000,
        1700000000300000000,
    ]
    assert s["/ground_truth/pose"][1][1].pose.position.x == 2.0


def test_folder_without_times_uses_rate_in_natural_order(tmp_path: Path) -> None:
    for i, name in enumerate(["scan_10", "scan_2", "scan_1"]):
        write_binary(tmp_path / f"{name}.pcd", sample_records(3 + i))
    poses = "\n".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0" for i in range(3)) + "\n"
    (tmp_path / "poses.txt").write_text(poses)
    frames = list(pcd.iter_frames(tmp_path, rate=4.0, start_ns=7, poses=tmp_path / "poses.txt"))
    assert [f.name for f in frames] == ["scan_1.pcd", "scan_2.pcd", "scan_10.pcd"]
    assert [f.stamp_ns for f in frames] == [7, 250_000_007, 500_000_007]
    assert [f.points.shape[0] for f in frames] == [5, 4, 3]
    assert [None if f.pose is None else f.pose[0, 3] for f in frames] == [0.0, 1.0, 2.0]


def test_empty_folder_raises(tmp_path: Path) -> None:
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(SourceError, match=r"no \.pcd files"):
        convert("pcd", tmp_path, tmp_path / "s.mcap")
    assert not (tmp_path / "s.mcap").exists()


@pytest.mark.skipif(not NEBULA_FILES, reason=f"shared nebula PCDs missing under {NEBULA}")
def test_real_nebula_pcds_parse() -> None:
    assert len(NEBULA_FILES) == 12
    for path in NEBULA_FILES:
        head = path.read_bytes()[:1000].decode("ascii", errors="replace")
        points = int(head.split("POINTS ")[1].split()[0])
        got = read_pcd(path)
        fields = head.split("FIELDS ")[1].split("\n")[0].split()
        assert got.shape == (points, 4 if "intensity" in fields else 3), path.name
        assert np.isfinite(got).all(), path.name
        r = np.linalg.norm(got[:, :3], axis=1)
        assert 0.5 < float(np.median(r)) < 100.0, path.name


@pytest.mark.skipif(not NEBULA_FILES, reason=f"shared nebula PCDs missing under {NEBULA}")
def test_real_vlp16_pcd_with_packed_fields(tmp_path: Path) -> None:
    path = NEBULA / "velodyne_vlp16.pcd"
    got = read_pcd(path)
    # an independent decode of the packed 27-byte record (f4 f4 f4 u1 u1 u2 f4 f4 f4 u4)
    data = path.read_bytes()
    body = data[data.index(b"DATA binary\n") + len(b"DATA binary\n") :]
    rec = np.frombuffer(
        body,
        dtype=np.dtype(
            [
                *[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "u1"), ("rt", "u1")],
                *[("ch", "<u2"), ("az", "<f4"), ("el", "<f4"), ("d", "<f4"), ("ts", "<u4")],
            ]
        ),
        count=got.shape[0],
    )
    np.testing.assert_array_equal(got, np.stack([rec["x"], rec["y"], rec["z"], rec["i"]], 1))
    np.testing.assert_allclose(np.linalg.norm(got[:, :3], axis=1), rec["d"], atol=2e-3)
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "000000.pcd").write_bytes(data)
    res = convert("pcd", tmp_path / "in", tmp_path / "s.mcap")
    ((_, msg),) = read_session(tmp_path / "s.mcap")["/points"]
    assert res.scans == 1 and msg.width == got.shape[0]
    np.testing.assert_array_equal(np.frombuffer(msg.data, "<f4").reshape(-1, 4), got)

"""``convert rosbag``: a bag copied into MCAP reads as the bag does; damage and misuse are one
line each and leave no half-written log."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from cvtstream.sources.logs import open_log
from cvtstream.sources.mcap_log import McapLog
from cvtstream.sources.scans import read_scans
from tests.conftest import run_cli, shared_path
from tests.sources.bags import mcap_to_bag, mcap_to_db3

NAME = "kitti00_sessionA_first_pass"


@pytest.fixture(scope="module")
def source() -> Path:
    return shared_path("data", "real", f"{NAME}.mcap")


@pytest.mark.parametrize("fmt", ["db3", "bag"])
def test_a_converted_bag_reads_as_the_bag_and_the_original(
    fmt: str, source: Path, tmp_path: Path
) -> None:
    bag = (mcap_to_db3(source, tmp_path / NAME, split_every=7) if fmt == "db3"
           else mcap_to_bag(source, tmp_path / f"{NAME}.bag"))  # fmt: skip
    out = tmp_path / "out.mcap"
    result = run_cli("convert", "rosbag", bag, "--out", out)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "30 messages, 10 point clouds" in result.stdout
    mcap = McapLog(out)
    assert mcap.mode == "indexed"
    encodings = {c.message_encoding for c in mcap.topics().values()}
    assert encodings == {"cdr" if fmt == "db3" else "ros1"}
    raw = [(m.topic, m.log_time, bytes(m.data)) for m in mcap.messages()]
    assert raw == [(m.topic, m.log_time, bytes(m.data)) for m in open_log(bag).messages()]
    scans = [list(read_scans(p, quiet=True)) for p in (out, bag, source)]
    for a, b, c in zip(*scans, strict=True):
        assert (
            (a.seq, a.stamp_ns, a.topic)
            == (b.seq, b.stamp_ns, b.topic)
            == (c.seq, c.stamp_ns, c.topic)
        )
        assert np.array_equal(a.points, c.points) and np.array_equal(b.points, c.points)
        assert a.pose is not None and c.pose is not None and np.array_equal(a.pose, c.pose)


def test_damaged_and_wrong_inputs_are_one_line_and_leave_no_output(
    source: Path, tmp_path: Path
) -> None:
    bag = mcap_to_db3(source, tmp_path / "drive")
    (part,) = bag.glob("*.db3")
    garbled = shutil.copytree(bag, tmp_path / "garbled")
    with (garbled / part.name).open("r+b") as f:
        f.seek(part.stat().st_size // 2)
        f.write(b"\xff" * 200_000)
    out = tmp_path / "part.mcap"
    result = run_cli("convert", "rosbag", garbled, "--out", out)
    assert result.returncode == 1
    assert f"{garbled}: rosbag2 bag damaged after" in result.stderr
    assert out.is_file()  # what came before the damage is kept, and said to be partial
    assert 0 < sum(1 for _ in McapLog(out).messages()) < 30

    truncated = shutil.copytree(bag, tmp_path / "truncated")
    with (truncated / part.name).open("r+b") as f:
        f.truncate(part.stat().st_size // 3)
    result = run_cli("convert", "rosbag", truncated, "--out", tmp_path / "t.mcap")
    assert result.returncode != 0
    assert f"{truncated}: unreadable rosbag2 bag" in result.stderr
    assert not (tmp_path / "t.mcap").exists()
    assert not list(tmp_path.glob(".t.mcap.*"))

    result = run_cli("convert", "rosbag", source, "--out", tmp_path / "m.mcap")
    assert result.returncode != 0 and "not one bag" in result.stderr
    result = run_cli("convert", "rosbag", bag, "--out", tmp_path / "p.mcap", "--poses", source)
    assert result.returncode != 0 and "a bag is copied as it is" in result.stderr

"""Units of work: every scan of every log in exactly one unit, big logs cut at chunks."""

from __future__ import annotations

import shutil
from pathlib import Path

from cvtstream.indexing.plan import fingerprint, plan_units
from cvtstream.sources.scans import read_scans
from cvtstream.sources.session_writer import SessionWriter


def test_one_unit_per_log_and_topic_when_logs_are_small(small_fleet: Path) -> None:
    plan = plan_units([small_fleet])
    assert [u.session for u in plan.units] == ["00-base", "01-reverse", "02-lane"]
    assert all(u.topic == "/velodyne_points" and u.parts == 1 for u in plan.units)
    assert all(u.expected_scans == 30 for u in plan.units)
    assert len({u.id for u in plan.units}) == 3 and not plan.failed and not plan.empty


def test_big_logs_are_cut_at_chunks_and_every_scan_is_in_one_part(small_fleet: Path) -> None:
    log = small_fleet / "00-base.mcap"
    (whole,) = plan_units([log]).units
    units = plan_units([log], split_bytes=1).units  # every chunk its own part
    assert len(units) > 2 and [u.part for u in units] == list(range(len(units)))
    assert sum(u.expected_scans or 0 for u in units) == 30
    seqs = []
    for unit in units:
        part = list(read_scans([unit.log], start_ns=unit.start_ns, end_ns=unit.end_ns))
        assert len(part) == unit.expected_scans
        seqs += [s.seq for s in part]
    assert seqs == list(range(30))  # numbered as in the whole log, none twice, none missing
    assert whole.id not in {u.id for u in units}


def test_bad_and_empty_inputs_are_reported_not_planned(tmp_path: Path, small_fleet: Path) -> None:
    (tmp_path / "notes.mcap").write_text("not a log")
    with SessionWriter(tmp_path / "poses-only.mcap") as writer:
        writer.write_message(
            "/odom_note", "geometry_msgs/msg/PoseStamped",
            {"header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "map"},
             "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                      "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
            1_000_000_000,
        )  # fmt: skip
    shutil.copy(small_fleet / "02-lane.mcap", tmp_path / "lane.mcap")
    plan = plan_units([tmp_path, tmp_path / "missing.mcap"])
    assert [u.session for u in plan.units] == ["lane"]
    assert any("notes.mcap" in f and "not an MCAP file" in f for f in plan.failed)
    assert any("missing.mcap" in f for f in plan.failed)
    assert plan.empty == [f"{(tmp_path / 'poses-only.mcap').resolve()}: no point cloud topics"]
    assert (
        plan_units([tmp_path / "lane.mcap"], topic="/other")
        .empty[0]
        .endswith("no point clouds on /other (has /velodyne_points)")
    )


def test_the_fingerprint_follows_the_content(tmp_path: Path, small_fleet: Path) -> None:
    a = tmp_path / "a.mcap"
    shutil.copy(small_fleet / "00-base.mcap", a)
    before = fingerprint(a)
    assert fingerprint(a) == before
    with a.open("r+b") as f:  # a recorder rewriting the end (the summary) changes it
        f.seek(-100, 2)
        f.write(b"\0" * 10)
    assert fingerprint(a) != before


def test_a_time_window_indexes_those_scans_numbered_as_in_the_whole_log(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import index_logs
    from cvtstream.sources.scans import read_scans
    from tests.conftest import shared_path

    log = shared_path("data", "real", "kitti00_sessionA_first_pass.mcap")
    every = list(read_scans(log, poses="none"))
    start, end = every[2].log_time_ns, every[7].log_time_ns  # scans 2..6
    out = tmp_path / "idx"
    spec = IndexSpec(descriptor="scancontext")
    result = index_logs([log], out, spec, start_ns=start, end_ns=end)
    assert result.exit_code == 0 and result.rows_written == 5
    assert sorted(pq.read_table(out / "descriptors").column("seq").to_pylist()) == [2, 3, 4, 5, 6]
    (unit,) = plan_units([log], start_ns=start, end_ns=end).units
    assert (unit.start_ns, unit.end_ns, unit.expected_scans) == (start, end, None)
    assert plan_units([log], start_ns=end * 2).units == []  # after the log: nothing to do

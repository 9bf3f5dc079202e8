"""The Foxglove view: what Foxglove will draw (read back with the mcap package, as Foxglove
reads it, and with cvtstream's own reader), its colours, its clouds where their poses put them,
and a view that is whole or absent whatever goes wrong on the way."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from cvtstream.errors import ConfigError, SourceError
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import MatchStage, index_logs, match_index
from cvtstream.retrieval import read_matches
from cvtstream.retrieval.matches import iter_parts, upgrade, write_part
from cvtstream.sources.mcap_log import McapLog
from cvtstream.sources.messages import MessageDecoder, decode_cloud
from cvtstream.sources.readback import ScanRef, read_back
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.logs import resolve_log
from cvtstream.store.parquet import PartWriter, part_metadata
from cvtstream.visualization import (
    CLASS_COLORS,
    CLOUDS,
    MATCHES,
    TRAJECTORIES,
    match_class,
    write_view,
)
from cvtstream.visualization import foxglove as fx
from tests.conftest import copy_index, shared_path

SESSIONS = ["00-base", "01-reverse", "02-lane"]


@pytest.fixture(scope="module")
def fleet_view(tmp_path_factory: pytest.TempPathFactory, context_index: Path) -> tuple[Path, Path]:
    """(index, matches): the small fleet's Scan Context index, every session against each of
    the others, top 3 (read-only)."""
    root = tmp_path_factory.mktemp("view")
    index = copy_index(context_index, root / "idx")
    match_index(index, MatchStage(out=root / "m", queries=["*"], db=["*"], top_k=3))
    return index, root / "m"


def _read(path: Path) -> dict[str, list[tuple[str, int, Any]]]:
    """topic -> [(schema name, log time, decoded message)], as Foxglove's reader sees them."""
    out: dict[str, list[tuple[str, int, Any]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema is not None
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, decoded))
    return out


def _segments(update: Any) -> dict[str, list[tuple[tuple[float, ...], tuple[float, ...]]]]:
    """Each match entity's line segments, (query end, db end)."""
    out = {}
    for entity in update.entities:
        (line,) = entity.lines
        assert line.type == line.LINE_LIST and len(line.points) % 2 == 0
        ends = [(p.x, p.y, p.z) for p in line.points]
        out[entity.id] = list(zip(ends[::2], ends[1::2], strict=True))
    return out


def _rgba(entity: Any) -> tuple[float, ...]:
    c = entity.lines[0].color
    return (c.r, c.g, c.b, c.a)


def _positions(index: Path) -> dict[tuple[str, int], tuple[float, float, float]]:
    out = {}
    for session, parts in IndexDir(index).sessions().items():
        for r in read_session(parts, columns=["seq", "x", "y", "z"]).to_pylist():
            out[(session, r["seq"])] = (r["x"], r["y"], r["z"])
    return out


def test_the_view_draws_each_trajectory_and_each_best_match_coloured_by_its_class(
    fleet_view: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = fleet_view
    summary = write_view(index, matches, tmp_path / "view.mcap")
    got = _read(tmp_path / "view.mcap")
    assert set(got) == {TRAJECTORIES, MATCHES}  # no clouds unless asked
    ((schema, stamp, paths),) = got[TRAJECTORIES]
    assert schema == "foxglove.SceneUpdate" and got[MATCHES][0][0] == "foxglove.SceneUpdate"
    parts = IndexDir(index).sessions()
    first = min(
        read_session(p, columns=["stamp_ns"])["stamp_ns"][0].as_py() for p in parts.values()
    )
    assert stamp == first == got[MATCHES][0][1]  # one message, shown from the first scan on
    assert [e.id for e in paths.entities] == SESSIONS == summary.sessions
    for entity in paths.entities:
        (line,) = entity.lines
        assert entity.frame_id == "map" and line.type == line.LINE_STRIP
        table = read_session(parts[entity.id], columns=["x", "y", "z"])
        want = np.stack([table[c].to_numpy() for c in "xyz"], axis=1)
        np.testing.assert_array_equal([(p.x, p.y, p.z) for p in line.points], want)
    assert len({_rgba(e) for e in paths.entities}) == 3  # one colour per session

    best = read_matches(matches).filter(pc.equal(pc.field("rank"), 0)).to_pylist()
    position = _positions(index)
    want_lines: dict[str, list[Any]] = {}
    for r in best:
        cls = match_class(r["is_true"], r["verified"])
        ends = (position[(r["query_session"], r["query_seq"])],
                position[(r["db_session"], r["db_seq"])])  # fmt: skip
        want_lines.setdefault(f"{r['query_session']} → {r['db_session']}/{cls}", []).append(ends)
    update = got[MATCHES][0][2]
    segments = _segments(update)
    assert summary.lines == len(best) == sum(map(len, segments.values())) == 3 * 2 * 30
    assert {k: sorted(v) for k, v in segments.items()} == {
        k: sorted(v) for k, v in want_lines.items()
    }
    assert {"true", "false"} <= {k.rsplit("/", 1)[1] for k in segments}  # both classes occur
    for entity in update.entities:
        assert entity.frame_id == "map"
        assert _rgba(entity) == CLASS_COLORS[entity.id.rsplit("/", 1)[1]]
        # Named query → database, as the report names its pairs.
        meta = {kv.key: kv.value for kv in entity.metadata}
        assert entity.id.rsplit("/", 1)[0] == f"{meta['query_session']} → {meta['db_session']}"

    # cvtstream's own reader sees the same file
    log = McapLog(tmp_path / "view.mcap")
    seen = [(m.topic, m.schema.name if m.schema else "") for m in log.messages()]
    assert sorted(seen) == [
        (MATCHES, "foxglove.SceneUpdate"),
        (TRAJECTORIES, "foxglove.SceneUpdate"),
    ]
    assert not log.damage


def _with_verification(matches: Path, out: Path) -> dict[str, dict[str, Any]]:
    """A copy of ``matches`` whose 00-base rows carry verification: a true rank-2 candidate
    verified, a false one past the top verified, a true best one rejected, and a best one whose
    ground truth is dropped. Returns those rows as written, by the class they should get."""
    picked: dict[str, dict[str, Any]] = {}
    for meta, table in iter_parts(matches):
        query = table["query_session"][0].as_py()
        rows = upgrade(table).to_pylist()
        if query == "00-base":
            taken: list[int] = []
            deeper = set(range(1, 10))
            for cls, ranks, is_true in [("verified", {2}, True), ("false", deeper, False),
                                        ("true", {0}, True), ("unknown", {0}, True)]:  # fmt: skip
                i = next(i for i, r in enumerate(rows) if r["rank"] in ranks
                         and r["is_true"] is is_true and i not in taken)  # fmt: skip
                taken.append(i)
                picked[cls] = rows[i]
            picked["verified"].update(verify_status="verified", verified=True)
            picked["false"].update(verify_status="verified", verified=True)
            picked["true"].update(verify_status="rejected", verified=False)
            picked["unknown"].update(is_true=None)
        write_part(out, query, pa.Table.from_pylist(rows, schema=upgrade(table).schema), meta)
    return picked


def test_verified_rows_are_drawn_at_any_rank_and_ground_truth_s_false_outranks_them(
    fleet_view: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = fleet_view
    picked = _with_verification(matches, tmp_path / "m")
    summary = write_view(index, tmp_path / "m", tmp_path / "view.mcap")
    assert summary.lines == 3 * 2 * 30 + 2  # the best rows, and the two verified deeper ones
    update = _read(tmp_path / "view.mcap")[MATCHES][0][2]
    segments = _segments(update)
    position = _positions(index)
    for cls, r in picked.items():
        assert match_class(r["is_true"], r["verified"]) == cls
        end = (position[("00-base", r["query_seq"])], position[(r["db_session"], r["db_seq"])])
        assert end in segments[f"00-base → {r['db_session']}/{cls}"], cls
    assert sum(len(v) for k, v in segments.items() if k.endswith("/verified")) == 1
    assert sum(len(v) for k, v in segments.items() if k.endswith("/unknown")) == 1
    for entity in update.entities:
        assert _rgba(entity) == CLASS_COLORS[entity.id.rsplit("/", 1)[1]]
    assert CLASS_COLORS["verified"][1] > 0.5 > CLASS_COLORS["verified"][0]  # green
    assert CLASS_COLORS["false"][0] > 0.5 > CLASS_COLORS["false"][1]  # red
    assert CLASS_COLORS["true"][2] > 0.5 > CLASS_COLORS["true"][0]  # blue
    assert len(set(CLASS_COLORS["unknown"][:3])) == 1  # grey


def _map_points(points: np.ndarray, pose: dict[str, float]) -> np.ndarray:
    rot = Rotation.from_quat([pose["qx"], pose["qy"], pose["qz"], pose["qw"]])
    shift = np.array([pose["x"], pose["y"], pose["z"]])
    return rot.apply(points[:, :3].astype(np.float64)) + shift


def _turn(a: dict[str, float], b: dict[str, float]) -> float:
    """Degrees between two scans' headings."""
    yaw = [Rotation.from_quat([r["qx"], r["qy"], r["qz"], r["qw"]]).as_euler("zyx")[0]
           for r in (a, b)]  # fmt: skip
    return float(np.degrees(abs(np.angle(np.exp(1j * (yaw[0] - yaw[1]))))))


def _gap(a: np.ndarray, b: np.ndarray, a_raw: np.ndarray, b_raw: np.ndarray) -> float:
    """Median distance from ``a``'s points to ``b``'s, off the ground (by the sensor frame's
    height: rings of ground around both sensors would look alike however they are placed)."""
    up_a, up_b = a_raw[:, 2] > -1.0, b_raw[:, 2] > -1.0
    gap, _ = cKDTree(b[up_b]).query(a[up_a])
    return float(np.median(gap))


def _scans(index: Path) -> dict[tuple[str, int], dict[str, Any]]:
    columns = ["log", "topic", "seq", "stamp_ns", "log_time_ns", "x", "y", "z", "qx", "qy",
               "qz", "qw"]  # fmt: skip
    return {
        (s, r["seq"]): r
        for s, parts in IndexDir(index).sessions().items()
        for r in read_session(parts, columns=columns).to_pylist()
    }


def test_clouds_decode_and_lie_where_their_scan_poses_put_them(
    fleet_view: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = fleet_view
    shown = ["00-base", "01-*"]
    summary = write_view(index, matches, tmp_path / "view.mcap", clouds=True, sessions=shown)
    assert summary.sessions == ["00-base", "01-reverse"] and summary.lines == 2 * 30
    assert summary.skipped_clouds == []
    best = [r for r in read_matches(matches).to_pylist() if r["rank"] == 0
            and {r["query_session"], r["db_session"]} == {"00-base", "01-reverse"}]  # fmt: skip
    ends = {r["query_stamp_ns"] for r in best} | {r["db_stamp_ns"] for r in best}
    scans = {r["stamp_ns"]: r for r in _scans(index).values()}
    assert len(scans) == 3 * 30  # a stamp names a scan
    clouds = _read(tmp_path / "view.mcap")[CLOUDS]
    assert summary.clouds == len(clouds) == len(ends)  # each end of a line, once
    rows = [scans[c.timestamp.ToNanoseconds()] for _, _, c in clouds]
    refs = [
        ScanRef(str(resolve_log(r["log"], index)),
                *(r[k] for k in ("topic", "seq", "stamp_ns", "log_time_ns")))
        for r in rows
    ]  # fmt: skip
    placed, raws = {}, {}
    for (schema, log_time, cloud), row, points in zip(clouds, rows, read_back(refs), strict=True):
        stamp = row["stamp_ns"]
        assert schema == "foxglove.PointCloud" and cloud.frame_id == "map" and log_time == stamp
        assert [(f.name, f.offset, f.type) for f in cloud.fields] == [
            ("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]  # fmt: skip
        assert cloud.point_stride == 12
        raw = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 3)
        assert isinstance(points, np.ndarray)
        np.testing.assert_array_equal(raw, points[:, :3])  # the sensor frame's points
        p, q = cloud.pose.position, cloud.pose.orientation
        pose = tuple(row[c] for c in ("x", "y", "z", "qx", "qy", "qz", "qw"))
        assert (p.x, p.y, p.z, q.x, q.y, q.z, q.w) == pose
        placed[stamp], raws[stamp] = _map_points(raw, row), raw

    # cvtstream's reader applies the pose itself: the same points in the map frame
    decoder = MessageDecoder()
    for msg in McapLog(tmp_path / "view.mcap").messages(topics=[CLOUDS]):
        stamp, frame, decoded = decode_cloud("foxglove.PointCloud", decoder.decode(msg))
        assert frame == "map" and msg.log_time == stamp
        np.testing.assert_allclose(decoded.points[:, :3], placed[stamp], atol=1e-3)

    # true matches driven the other way overlay in the map, not as recorded (the nearest 8:
    # some views see other faces of the buildings, so their medians are compared)
    turned = sorted((r["geo_distance_m"], r["query_stamp_ns"], r["db_stamp_ns"]) for r in best
                    if r["is_true"] and _turn(scans[r["query_stamp_ns"]],
                                              scans[r["db_stamp_ns"]]) > 150)[:8]  # fmt: skip
    in_map = np.median([_gap(placed[q], placed[d], raws[q], raws[d]) for _, q, d in turned])
    as_recorded = np.median([_gap(raws[q], raws[d], raws[q], raws[d]) for _, q, d in turned])
    # (which 8 depends on the matcher: Scan Context as published finds reverse pairs up to 3 m
    # apart, whose facades overlay within 0.65 m; as recorded they lie 3.6 m apart)
    assert len(turned) == 8 and in_map < 1.0 and as_recorded > 3 * in_map, (in_map, as_recorded)

    # capped, the lines' classes choose: false ones (what a user looks for) before true ones
    capped = write_view(index, matches, tmp_path / "capped.mcap", clouds=True, max_clouds=6,
                        sessions=shown)  # fmt: skip
    false_ends = {s for r in best if r["is_true"] is False for s in (r["query_stamp_ns"],
                                                                     r["db_stamp_ns"])}  # fmt: skip
    got = {c.timestamp.ToNanoseconds() for _, _, c in _read(tmp_path / "capped.mcap")[CLOUDS]}
    assert capped.clouds == len(got) == 6 and got <= false_ends


def _rewrite_index(src: Path, dst: Path, edit: Callable[[str, pa.Table], pa.Table]) -> Path:
    """A copy of the index at ``src`` whose session tables went through ``edit``."""
    for session, parts in IndexDir(src).sessions().items():
        for part in parts:
            table = edit(session, pq.read_table(part))
            with PartWriter(IndexDir(dst).part_path(session, part.stem.removeprefix("part-")),
                            table.schema, part_metadata(part)) as w:  # fmt: skip
                w.write(table)
    return dst


def _set(table: pa.Table, name: str, values: pa.Array) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, values)


def test_a_moved_log_leaves_its_clouds_out_with_the_reason_and_the_view_is_written(
    fleet_view: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = fleet_view
    gone = str(tmp_path / "moved" / "01-reverse.mcap")

    def move(session: str, table: pa.Table) -> pa.Table:
        if session != "01-reverse":
            return table
        return _set(table, "log", pa.array([gone] * len(table)))

    moved = _rewrite_index(index, tmp_path / "idx", move)
    summary = write_view(moved, matches, tmp_path / "view.mcap", clouds=True, max_clouds=400)
    assert summary.lines == 3 * 2 * 30
    assert summary.skipped_clouds and all(
        r.startswith(gone) and "log not found" in r for r in summary.skipped_clouds
    )
    got = _read(tmp_path / "view.mcap")
    stamps = {r["stamp_ns"] for k, r in _scans(moved).items() if k[0] == "01-reverse"}
    assert len(got[CLOUDS]) == summary.clouds > 0
    assert not {c.timestamp.ToNanoseconds() for _, _, c in got[CLOUDS]} & stamps
    best = read_matches(matches).filter(pc.equal(pc.field("rank"), 0)).to_pylist()
    ends = {(r["query_session"], r["query_seq"]) for r in best}
    ends |= {(r["db_session"], r["db_seq"]) for r in best}
    assert summary.clouds + len(summary.skipped_clouds) == len(ends)  # every end, once
    assert len(summary.skipped_clouds) == sum(1 for k in ends if k[0] == "01-reverse")


def test_a_session_without_poses_is_left_out_and_without_any_the_index_is_refused(
    fleet_view: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = fleet_view

    def unposed(which: set[str], columns: str = "x y z qx qy qz qw") -> Callable[..., pa.Table]:
        def edit(session: str, table: pa.Table) -> pa.Table:
            if session not in which:
                return table
            for c in columns.split():
                table = _set(table, c, pa.nulls(len(table), pa.float64()))
            return table

        return edit

    some = _rewrite_index(index, tmp_path / "some", unposed({"02-lane"}))
    summary = write_view(some, matches, tmp_path / "view.mcap")
    assert summary.sessions == ["00-base", "01-reverse"]
    assert summary.skipped_sessions == ["02-lane: no scan has a pose; its trajectory is left out"]
    assert summary.lines == 2 * 30 and summary.lines_without_pose == 4 * 30  # 02-lane's, either end
    drawn = _segments(_read(tmp_path / "view.mcap")[MATCHES][0][2])
    assert {k.split("/")[0] for k in drawn} == {"00-base → 01-reverse", "01-reverse → 00-base"}

    # positions without orientations: the lines are drawn, the clouds cannot be placed
    unturned = _rewrite_index(index, tmp_path / "unturned", unposed({"02-lane"}, "qx qy qz qw"))
    summary = write_view(unturned, matches, tmp_path / "clouds.mcap", clouds=True,
                         sessions=["00-*", "02-*"])  # fmt: skip
    assert summary.lines == 2 * 30 and summary.clouds > 0 and summary.skipped_clouds
    reasons = {r.split(" #")[0] + ":" + r.split(":", 1)[1] for r in summary.skipped_clouds}
    assert reasons == {"02-lane: the scan has a position but no orientation"}

    none = _rewrite_index(index, tmp_path / "none", unposed(set(SESSIONS)))
    with pytest.raises(SourceError, match=rf"^{tmp_path / 'none'}: no session has poses"):
        write_view(none, matches, tmp_path / "other.mcap")
    assert not (tmp_path / "other.mcap").exists()


def test_bad_inputs_are_one_line_errors_naming_the_file(
    fleet_view: tuple[Path, Path], tmp_path: Path
) -> None:
    index, matches = fleet_view
    out = tmp_path / "view.mcap"
    with pytest.raises(SourceError, match=rf"^{tmp_path / 'nothing'}: not a descriptor index"):
        write_view(tmp_path / "nothing", matches, out)
    with pytest.raises(SourceError, match=rf"^{tmp_path / 'nothing'}: no matches found"):
        write_view(index, tmp_path / "nothing", out)
    with pytest.raises(ConfigError, match=r"no session 09-\* \(sessions: 00-base, 01-reverse"):
        write_view(index, matches, out, sessions=["09-*"])
    with pytest.raises(ConfigError, match="max_clouds must be 0 or more, not -1"):
        write_view(index, matches, out, clouds=True, max_clouds=-1)
    assert list(tmp_path.iterdir()) == []


def test_a_crash_mid_write_leaves_no_view_and_an_earlier_one_untouched(
    fleet_view: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    index, matches = fleet_view
    out = tmp_path / "view.mcap"
    calls = []

    def crash(scan: Any, rotation: Any, points: Any) -> Any:
        calls.append(scan)
        if len(calls) == 3:
            raise RuntimeError("killed")
        return real(scan, rotation, points)

    real = fx._cloud
    monkeypatch.setattr(fx, "_cloud", crash)
    with pytest.raises(RuntimeError, match="killed"):
        write_view(index, matches, out, clouds=True)
    assert list(tmp_path.iterdir()) == []  # neither the view nor its temporary

    monkeypatch.setattr(fx, "_cloud", real)
    write_view(index, matches, out)
    before = out.read_bytes()
    calls.clear()
    monkeypatch.setattr(fx, "_cloud", crash)
    with pytest.raises(RuntimeError, match="killed"):
        write_view(index, matches, out, clouds=True)
    assert out.read_bytes() == before
    assert sorted(tmp_path.iterdir()) == sorted([out, fx.layout_path(out)])  # no temporaries


def test_kitti_08_s_reverse_revisit_view_reads_back_with_its_clouds(tmp_path: Path) -> None:
    real = shared_path("data", "real")
    logs = [real / "kitti08_sessionA.mcap", real / "kitti08_sessionB_reverse_revisit.mcap"]
    assert index_logs(logs, tmp_path / "idx", IndexSpec(descriptor="scancontext")).exit_code == 0
    stage = MatchStage(out=tmp_path / "m", queries=["kitti08_sessionB_reverse_revisit"],
                       db=["kitti08_sessionA"], top_k=1)  # fmt: skip
    match_index(tmp_path / "idx", stage)
    summary = write_view(tmp_path / "idx", tmp_path / "m", tmp_path / "view.mcap", clouds=True,
                         max_clouds=4)  # fmt: skip
    assert summary.sessions == ["kitti08_sessionA", "kitti08_sessionB_reverse_revisit"]
    assert (summary.lines, summary.clouds, summary.skipped_clouds) == (1, 2, [])  # a scan each
    got = _read(tmp_path / "view.mcap")
    assert list(_segments(got[MATCHES][0][2])) == [
        "kitti08_sessionB_reverse_revisit → kitti08_sessionA/true"  # query → database
    ]
    raws = [np.frombuffer(c.data, "<f4").reshape(-1, 3) for _, _, c in got[CLOUDS]]
    decoder = MessageDecoder()
    placed = []
    for msg in McapLog(tmp_path / "view.mcap").messages(topics=[CLOUDS]):
        _, frame, decoded = decode_cloud("foxglove.PointCloud", decoder.decode(msg))
        assert frame == "map" and len(decoded.points) > 10_000
        placed.append(decoded.points[:, :3])
    # the same street driven both ways (150 deg turned): it overlays in the map
    in_map = _gap(placed[0], placed[1], raws[0], raws[1])
    as_recorded = _gap(raws[0], raws[1], raws[0], raws[1])
    assert in_map < 0.75 and as_recorded > 2 * in_map, (in_map, as_recorded)


def test_the_header_names_cvtstream_and_each_schema_is_written_once(
    fleet_view: tuple[Path, Path], tmp_path: Path
) -> None:
    """The header says what wrote the file (not the mcap library), and trajectories and
    matches, both SceneUpdate, share one schema record."""
    import cvtstream

    index, matches = fleet_view
    out = tmp_path / "view.mcap"
    write_view(index, matches, out, clouds=True, max_clouds=2, sessions=["00-base", "01-*"])
    with out.open("rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
    assert header.library == f"cvtstream {cvtstream.__version__}"
    assert summary is not None
    names = sorted(schema.name for schema in summary.schemas.values())
    assert names == ["foxglove.PointCloud", "foxglove.SceneUpdate"]
    by_topic = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert by_topic == {TRAJECTORIES: "foxglove.SceneUpdate", MATCHES: "foxglove.SceneUpdate",
                        CLOUDS: "foxglove.PointCloud"}  # fmt: skip


@pytest.mark.parametrize("clouds", [False, True])
def test_a_layout_beside_the_view_shows_the_topics_it_holds(
    fleet_view: tuple[Path, Path], tmp_path: Path, clouds: bool
) -> None:
    index, matches = fleet_view
    out = tmp_path / "view.mcap"
    summary = write_view(index, matches, out, clouds=clouds, max_clouds=2)
    assert summary.layout == tmp_path / "view.layout.json" == fx.layout_path(out)
    assert summary.summary()["layout"] == str(summary.layout)
    layout = json.loads(summary.layout.read_text())
    with out.open("rb") as f:
        written = make_reader(f).get_summary()
    assert written is not None
    topics = {c.topic for c in written.channels.values()}
    assert topics == ({TRAJECTORIES, MATCHES, CLOUDS} if clouds else {TRAJECTORIES, MATCHES})
    panels = layout["configById"]
    scene = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert set(scene["topics"]) == topics and scene["followTf"] == "map"
    assert all(shown["visible"] for shown in scene["topics"].values())
    raw = next(v for k, v in panels.items() if k.startswith("RawMessages!"))
    assert raw["topicPath"] == MATCHES
    tree = layout["layout"]  # every panel the tree names is configured, and the reverse
    assert {tree["first"], tree["second"]} == set(panels)

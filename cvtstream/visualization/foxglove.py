"""An index and its matches as one MCAP that Foxglove's 3D panel opens as it is.

:func:`write_view` runs these steps:

1. pick the match rows to draw (:func:`_pick_rows`), one query session at a time;
2. read each session's positions, and the poses of the scans those rows name
   (:func:`_read_sessions`), one session at a time and never the descriptors;
3. build the trajectories and the match lines (:func:`_trajectories`, :func:`_match_lines`);
4. with ``clouds``, read the matched scans back from their logs (:func:`_clouds`);
5. write it all into one MCAP that takes its name only when whole (:mod:`cvtstream.atomic`),
   and beside it a Foxglove layout (:func:`layout`) whose panels show what the MCAP holds.

Everything is drawn in the index's world frame, named ``map``: clouds carry their scan's pose,
so no transforms are needed. Trajectories and matches are one ``SceneUpdate`` each, stamped at
the earliest scan shown: Foxglove shows a topic's latest message before the playhead, so a
message per session would hide all but one session after a seek, and sessions recorded days
apart would appear one by one.

Which rows are drawn: every rank-0 row (each query's best candidate), and every verified row
whatever its rank, as registration's accepted loop closures are what a pose graph takes;
rejected deeper candidates would only be clutter. Without verification: the rank-0 rows.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any, NamedTuple

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.well_known import MessageEncoding
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from cvtstream import __version__
from cvtstream.atomic import atomic_file, write_text_atomic
from cvtstream.errors import ConfigError, InvalidArgumentError, SourceError
from cvtstream.evaluation.direction import pair_label
from cvtstream.retrieval.matches import iter_parts
from cvtstream.retrieval.matching import select
from cvtstream.sources.readback import ScanRef, Unreadable, read_back
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.logs import resolve_logs

__all__ = ["CLASS_COLORS", "CLOUDS", "FRAME", "MATCHES", "TRAJECTORIES", "ViewSummary",
           "layout", "layout_path", "match_class", "write_view"]  # fmt: skip

FRAME = "map"
TRAJECTORIES = "/cvtstream/trajectories"
MATCHES = "/cvtstream/matches"
CLOUDS = "/cvtstream/clouds"

RGBA = tuple[float, float, float, float]
Rotation = tuple[float, float, float, float]  # a unit quaternion: x, y, z, w
Key = tuple[str, int]  # a scan: (session, seq)
#: A match line's colour by class, in the order clouds are chosen when they are capped.
#: Blue, not yellow, for "true": it stays apart from green and red on a dark or light grid.
CLASS_COLORS: dict[str, RGBA] = {
    "verified": (0.1, 0.8, 0.2, 1.0),  # green: registration accepted it
    "false": (0.9, 0.1, 0.1, 1.0),  # red: ground truth says another place (even if verified)
    "true": (0.2, 0.45, 1.0, 1.0),  # blue: the right place, not verified
    "unknown": (0.6, 0.6, 0.6, 1.0),  # grey: no ground truth
}
#: One colour per session (matplotlib's tab10), reused past ten sessions.
SESSION_COLORS: list[RGBA] = [
    (0.12, 0.47, 0.71, 1.0), (1.0, 0.5, 0.05, 1.0), (0.17, 0.63, 0.17, 1.0),
    (0.84, 0.15, 0.16, 1.0), (0.58, 0.4, 0.74, 1.0), (0.55, 0.34, 0.29, 1.0),
    (0.89, 0.47, 0.76, 1.0), (0.5, 0.5, 0.5, 1.0), (0.74, 0.74, 0.13, 1.0),
    (0.09, 0.75, 0.81, 1.0),
]  # fmt: skip
#: Scans read back per call: bounds the points held at once.
READ_BATCH = 16

_MATCH_COLUMNS = ["query_session", "query_seq", "db_session", "db_seq", "rank", "is_true",
                  "verified"]  # fmt: skip
_INDEX_COLUMNS = ["log", "topic", "seq", "stamp_ns", "log_time_ns", "x", "y", "z", "qx", "qy",
                  "qz", "qw"]  # fmt: skip


@dataclass(frozen=True)
class ViewSummary:
    """What a view holds, and what it left out and why."""

    out: Path
    sessions: list[str]  # those whose trajectory was drawn
    lines: int
    clouds: int
    skipped_clouds: list[str]
    skipped_sessions: list[str]
    lines_without_pose: int  # rows picked but not drawn: a scan without a pose
    layout: Path  # the Foxglove layout written beside ``out``

    def summary(self) -> dict[str, Any]:
        """What ``foxglove --json`` ends with."""
        return {"out": str(self.out), "layout": str(self.layout), "sessions": self.sessions,
                "lines": self.lines,
                "clouds": self.clouds, "skipped_clouds": self.skipped_clouds,
                "skipped_sessions": self.skipped_sessions,
                "lines_without_pose": self.lines_without_pose}  # fmt: skip


class _Row(NamedTuple):
    query: str
    query_seq: int
    db: str
    db_seq: int
    cls: str


@dataclass(frozen=True)
class _Scan:
    position: npt.NDArray[np.float64]
    rotation: Rotation | None  # None: a position without an orientation
    ref: ScanRef


def write_view(
    index_dir: str | Path,
    matches_dir: str | Path,
    out: str | Path,
    *,
    clouds: bool = False,
    max_clouds: int = 200,
    sessions: Sequence[str] | None = None,
    logs: str | Path | None = None,
) -> ViewSummary:
    """Write the Foxglove view of ``index_dir`` and ``matches_dir`` to ``out``.

    ``sessions`` (names or globs) limits the view to those sessions and the matches among
    them; ``clouds`` adds the scans of the lines drawn (at most ``max_clouds``). Unreadable
    scans and sessions without poses are left out and said in the summary, never raised.
    """
    if max_clouds < 0:
        raise ConfigError(f"max_clouds must be 0 or more, not {max_clouds}")
    index = Path(index_dir)
    parts = IndexDir(index).sessions()
    shown = select(list(parts), sessions, str(index)) if sessions else list(parts)
    rows = _pick_rows(matches_dir, set(shown) if sessions else None)
    wanted: dict[str, set[int]] = defaultdict(set)
    for row in rows:
        wanted[row.query].add(row.query_seq)
        wanted[row.db].add(row.db_seq)
    paths, scans, start_ns, skipped_sessions = _read_sessions(index, parts, shown, wanted)
    drawn = [r for r in rows if (r.query, r.query_seq) in scans and (r.db, r.db_seq) in scans]
    if clouds:
        scans = _located(scans, index, logs)
    with atomic_file(out) as f:
        writer = _ViewWriter(f)
        writer.write(TRAJECTORIES, _trajectories(paths, start_ns), start_ns)
        writer.write(MATCHES, _match_lines(drawn, scans, start_ns), start_ns)
        written, skipped_clouds = 0, list[str]()
        if clouds:
            for stamp, cloud in _clouds(drawn, scans, max_clouds, skipped_clouds):
                writer.write(CLOUDS, cloud, stamp)
                written += 1
        writer.finish()
    beside = layout_path(out)
    write_text_atomic(beside, json.dumps(layout(writer.topics), indent=2) + "\n")
    return ViewSummary(
        out=Path(out),
        sessions=list(paths),
        lines=len(drawn),
        clouds=written,
        skipped_clouds=skipped_clouds,
        skipped_sessions=skipped_sessions,
        lines_without_pose=len(rows) - len(drawn),
        layout=beside,
    )


class _ViewWriter:
    """Protobuf messages into an MCAP whose header names cvtstream (mcap_protobuf's Writer
    names itself and registers a schema per channel: here each schema is written once and
    shared by every channel of its type)."""

    def __init__(self, output: IO[bytes]) -> None:
        self._writer = McapWriter(output)
        self._writer.start(profile="", library=f"cvtstream {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.topics: dict[str, str] = {}  # topic: schema name, in the order first written

    def write(self, topic: str, message: Any, stamp_ns: int) -> None:
        name = type(message).DESCRIPTOR.full_name
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = register_schema(self._writer, type(message))
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf,
                schema_id=self._schemas[name],
            )  # fmt: skip
            self.topics[topic] = name
        elif self.topics[topic] != name:
            raise InvalidArgumentError(f"topic {topic} holds {self.topics[topic]}, not {name}")
        self._writer.add_message(channel_id=self._channels[topic], log_time=stamp_ns,
                                 publish_time=stamp_ns,
                                 data=message.SerializeToString())  # fmt: skip

    def finish(self) -> None:
        self._writer.finish()  # type: ignore[no-untyped-call]


def layout_path(out: str | Path) -> Path:
    """Where the layout of the view ``out`` goes: ``VIEW.mcap`` -> ``VIEW.layout.json``."""
    path = Path(out)
    return path.with_name(f"{path.stem if path.suffix == '.mcap' else path.name}.layout.json")


def layout(topics: dict[str, str]) -> dict[str, Any]:
    """A Foxglove layout (Layouts > Import from file) for a view with these topics: a 3D panel
    in the ``map`` frame showing each of them, beside the match lines' messages (each line's
    entity says which scans it joins and its class), so the matches show without arranging
    panels."""
    scene, raw = "3D!cvtstream", "RawMessages!cvtstream"
    shown: dict[str, dict[str, Any]] = {}
    for topic, schema in topics.items():
        shown[topic] = {"visible": True}
        if schema.endswith("PointCloud"):
            shown[topic] |= {"colorField": "z", "colorMode": "colormap", "pointSize": 2}
    camera = {
        "perspective": True,
        "distance": 150,
        "phi": 50,
        "thetaOffset": 45,
        "target": [0, 0, 0],
        "targetOffset": [0, 0, 0],
        "targetOrientation": [0, 0, 0, 1],
        "fovy": 45,
        "near": 0.5,
        "far": 5000,
    }
    grid = {"layerId": "foxglove.Grid", "visible": True, "frameId": FRAME, "size": 500}
    return {
        "configById": {
            scene: {
                "followMode": "follow-none",
                "followTf": FRAME,
                "cameraState": camera,
                "topics": shown,
                "layers": {"grid": grid},
            },
            raw: {
                "topicPath": MATCHES if MATCHES in topics else next(iter(topics), ""),
                "diffEnabled": False,
                "diffMethod": "custom",
                "diffTopicPath": "",
                "showFullMessageForDiff": False,
            },
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {"first": scene, "second": raw, "direction": "row", "splitPercentage": 70},
    }


def match_class(is_true: bool | None, verified: bool | None) -> str:
    """A row's class; ground truth's "false" outranks verification, as an accepted wrong
    loop closure is the error a user opens the view to find."""
    if is_true is False:
        return "false"
    if verified:
        return "verified"
    return "unknown" if is_true is None else "true"


def _pick_rows(matches_dir: str | Path, shown: set[str] | None) -> list[_Row]:
    """The rows to draw (module docstring), from the query sessions of ``shown`` (all: None)."""
    rows: list[_Row] = []
    for _, table in iter_parts(matches_dir, only=shown, columns=_MATCH_COLUMNS):
        keep = pc.or_(pc.equal(table["rank"], 0), pc.fill_null(table["verified"], False))
        if shown is not None:
            keep = pc.and_(keep, pc.is_in(table["db_session"], pa.array(sorted(shown))))
        for r in table.filter(keep).to_pylist():
            cls = match_class(r["is_true"], r["verified"])
            rows.append(_Row(r["query_session"], r["query_seq"], r["db_session"], r["db_seq"], cls))
    return rows


def _read_sessions(
    index: Path, parts: dict[str, list[Path]], shown: list[str], wanted: dict[str, set[int]]
) -> tuple[dict[str, npt.NDArray[np.float64]], dict[Key, _Scan], int, list[str]]:
    """Each shown session's posed positions, the wanted scans with a pose, the earliest stamp
    and why sessions were left out. A session's rows are dropped before the next is read."""
    paths: dict[str, npt.NDArray[np.float64]] = {}
    scans: dict[Key, _Scan] = {}
    stamps: list[int] = []
    skipped: list[str] = []
    for session in dict.fromkeys([*shown, *wanted]):
        if session not in parts:
            continue  # named by the matches only: its rows count as without a pose
        table = read_session(parts[session], columns=_INDEX_COLUMNS)
        xyz = _floats(table, ["x", "y", "z"])
        posed = np.asarray(np.isfinite(xyz).all(axis=1), dtype=np.bool_)
        if session in shown:
            if not posed.any():
                skipped.append(f"{session}: no scan has a pose; its trajectory is left out")
            else:
                paths[session] = xyz[posed]
                stamps.append(int(table["stamp_ns"][0].as_py()))
        scans.update(_scans(session, table, xyz, posed, wanted.get(session, set())))
    if not paths:
        raise SourceError(index, "no session has poses: a view needs scan positions")
    return paths, scans, min(stamps), skipped


def _floats(table: pa.Table, columns: list[str]) -> npt.NDArray[np.float64]:
    """[N, len(columns)] float64, NaN where null."""
    cols = [pc.fill_null(table[c], np.nan).to_numpy().astype(np.float64) for c in columns]
    return np.stack(cols, axis=1).reshape(-1, len(columns))


def _scans(
    session: str, table: pa.Table, xyz: npt.NDArray[np.float64], posed: npt.NDArray[np.bool_],
    seqs: set[int],
) -> dict[Key, _Scan]:  # fmt: skip
    """The scans of ``seqs`` that have a position, keyed by (session, seq)."""
    seq = table["seq"].to_numpy()
    rows = np.flatnonzero(np.isin(seq, np.fromiter(seqs, np.int64, len(seqs))) & posed)
    picked = table.take(rows)
    quat = _floats(picked, ["qx", "qy", "qz", "qw"])
    refs = picked.select(["log", "topic", "seq", "stamp_ns", "log_time_ns"]).to_pylist()
    out: dict[Key, _Scan] = {}
    for i, q, r in zip(rows.tolist(), quat, refs, strict=True):
        rotation = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        out.setdefault((session, r["seq"]), _Scan(
            xyz[i], rotation if np.isfinite(q).all() else None, ScanRef(**r)
        ))  # fmt: skip
    return out


def _located(scans: dict[Key, _Scan], index: Path, logs: str | Path | None) -> dict[Key, _Scan]:
    """The scans with each ref naming the file to read (the stored log resolved)."""
    found = resolve_logs((s.ref.log for s in scans.values() if s.ref.log), index, logs)
    return {k: replace(s, ref=replace(s.ref, log=str(found.get(s.ref.log, s.ref.log))))
            for k, s in scans.items()}  # fmt: skip


def _color(rgba: RGBA) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _entity(
    entity_id: str, stamp_ns: int, lines: LinePrimitive, meta: dict[str, object]
) -> SceneEntity:
    entity = SceneEntity(frame_id=FRAME, id=entity_id, lines=[lines])
    entity.timestamp.FromNanoseconds(stamp_ns)
    entity.metadata.extend(KeyValuePair(key=k, value=str(v)) for k, v in meta.items())
    return entity


def _line(
    kind: LinePrimitive.Type.ValueType,
    points: npt.NDArray[np.float64],
    rgba: RGBA,
    thickness: float,
) -> LinePrimitive:
    line = LinePrimitive(type=kind, thickness=thickness, scale_invariant=True, color=_color(rgba))
    line.pose.orientation.w = 1.0  # a zero quaternion draws nothing
    line.points.extend(Point3(x=p[0], y=p[1], z=p[2]) for p in points.tolist())
    return line


def _trajectories(paths: dict[str, npt.NDArray[np.float64]], stamp_ns: int) -> SceneUpdate:
    """One entity per session, its positions as a line strip."""
    update = SceneUpdate()
    for i, (session, xyz) in enumerate(paths.items()):
        line = _line(LinePrimitive.LINE_STRIP, xyz, SESSION_COLORS[i % len(SESSION_COLORS)], 3.0)
        update.entities.append(_entity(session, stamp_ns, line, {"scans": len(xyz)}))
    return update


def _match_lines(rows: list[_Row], scans: dict[Key, _Scan], stamp_ns: int) -> SceneUpdate:
    """One entity per (query session, database session, class), so each can be toggled alone;
    named ``query → database/class``."""
    groups: dict[tuple[str, str, str], list[_Row]] = defaultdict(list)
    for row in rows:
        groups[(row.query, row.db, row.cls)].append(row)
    update = SceneUpdate()
    for (query, db, cls), group in sorted(groups.items()):
        ends = [
            scans[k].position for r in group for k in ((r.query, r.query_seq), (r.db, r.db_seq))
        ]
        line = _line(LinePrimitive.LINE_LIST, np.array(ends), CLASS_COLORS[cls], 2.0)
        meta = {"query_session": query, "db_session": db, "class": cls, "lines": len(group)}
        update.entities.append(_entity(f"{pair_label(query, db)}/{cls}", stamp_ns, line, meta))
    return update


def _clouds(
    rows: list[_Row], scans: dict[Key, _Scan], limit: int, skipped: list[str]
) -> Iterator[tuple[int, PointCloud]]:
    """(stamp, cloud) of the drawn lines' scans, in stamp order, the most telling classes'
    first when capped; what cannot be read back is appended to ``skipped``."""
    order = list(CLASS_COLORS)
    keys: dict[Key, None] = {}
    for r in sorted(rows, key=lambda r: order.index(r.cls)):
        keys.update(dict.fromkeys([(r.query, r.query_seq), (r.db, r.db_seq)]))
    chosen = sorted(list(keys)[:limit], key=lambda k: scans[k].ref.stamp_ns)
    placed: list[tuple[_Scan, Rotation]] = []
    for k in chosen:
        rotation = scans[k].rotation
        if rotation is None:
            skipped.append(f"{k[0]} #{k[1]}: the scan has a position but no orientation")
        else:
            placed.append((scans[k], rotation))
    for at in range(0, len(placed), READ_BATCH):
        batch = placed[at : at + READ_BATCH]
        for (scan, rotation), points in zip(batch, read_back([s.ref for s, _ in batch]),
                                            strict=True):  # fmt: skip
            if isinstance(points, Unreadable):
                skipped.append(points.reason)
            else:
                yield scan.ref.stamp_ns, _cloud(scan, rotation, points)


def _cloud(scan: _Scan, rotation: Rotation, points: npt.NDArray[np.float32]) -> PointCloud:
    """The scan's points as read (sensor frame) with its pose: Foxglove places them, and
    float32 keeps its precision far from the map's origin."""
    fields = [PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
              for i, n in enumerate("xyz")]  # fmt: skip
    xyz = np.ascontiguousarray(points[:, :3], dtype="<f4")
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = scan.position.tolist()
    q = pose.orientation
    q.x, q.y, q.z, q.w = rotation
    cloud = PointCloud(
        frame_id=FRAME, pose=pose, point_stride=12, fields=fields, data=xyz.tobytes()
    )
    cloud.timestamp.FromNanoseconds(scan.ref.stamp_ns)
    return cloud

"""What a log holds: topics, point clouds, pose sources, time span and damage, from one pass.

The pass decodes every point cloud (not only the summary's counts), so a bad cloud layout or a
damaged chunk shows up here before a long indexing run trips on it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cvtstream.errors import CvtstreamError, FileError, MessageDecodeError
from cvtstream.sources.logs import open_log
from cvtstream.sources.messages import POINT_CLOUD_SCHEMAS, MessageDecoder, decode_cloud
from cvtstream.sources.pointcloud import layout_from_pointcloud2
from cvtstream.sources.pose_messages import POSE_SCHEMAS, samples_from_message
from cvtstream.sources.pose_samples import TransformSample


@dataclass
class TopicInfo:
    topic: str
    schema: str | None
    encoding: str
    count: int = 0


@dataclass
class CloudTopicInfo:
    topic: str
    schema: str
    frame_id: str = ""
    fields: list[str] = field(default_factory=list)
    scans: int = 0
    bad_scans: int = 0
    points_min: int = 0
    points_max: int = 0
    points_mean: float = 0.0
    nonfinite_points: int = 0
    no_return_points: int = 0
    rate_hz: float | None = None
    first_error: str | None = None


@dataclass
class PoseTopicInfo:
    topic: str
    schema: str
    count: int = 0
    frames: list[str] = field(default_factory=list)


@dataclass
class LogInspection:
    """The answer ``cvtstream inspect`` prints; ``to_dict`` is its ``--json`` form.

    ``size_bytes`` is the file's size on disk, also when it is no log; None where there is no
    file to measure (a missing path, a directory).
    """

    path: str
    size_bytes: int | None = None
    summary: bool = False
    read_mode: str | None = None
    summary_note: str | None = None
    messages: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    topics: list[TopicInfo] = field(default_factory=list)
    point_cloud_topics: list[CloudTopicInfo] = field(default_factory=list)
    pose_topics: list[PoseTopicInfo] = field(default_factory=list)
    damage: str | None = None
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def inspect_log(path: str | Path) -> LogInspection:
    """Inspect one log; never raises for a bad file: ``error`` and ``damage`` say what is wrong."""
    info = LogInspection(path=str(path))
    try:
        mcap = open_log(path)
    except CvtstreamError as exc:
        info.error = exc.reason if isinstance(exc, FileError) else str(exc)
        info.size_bytes = _file_size(Path(path))
        return info
    info.size_bytes = mcap.size
    info.summary = mcap.summary is not None
    info.read_mode = mcap.mode
    info.summary_note = mcap.summary_problem
    decoder = MessageDecoder()
    topics: dict[int, TopicInfo] = {}
    clouds: dict[str, CloudTopicInfo] = {}
    cloud_stamps: dict[str, list[int]] = {}
    poses: dict[str, PoseTopicInfo] = {}
    tf_edges: dict[str, set[str]] = {}
    for msg in mcap.messages():
        info.messages += 1
        if info.start_ns is None or msg.log_time < info.start_ns:
            info.start_ns = msg.log_time
        if info.end_ns is None or msg.log_time > info.end_ns:
            info.end_ns = msg.log_time
        schema = msg.schema.name if msg.schema is not None else None
        topic = topics.get(msg.channel.id)
        if topic is None:
            topic = TopicInfo(msg.topic, schema, msg.channel.message_encoding)
            topics[msg.channel.id] = topic
        topic.count += 1
        if schema in POINT_CLOUD_SCHEMAS:
            assert schema is not None
            cloud = clouds.setdefault(msg.topic, CloudTopicInfo(msg.topic, schema))
            _inspect_cloud(cloud, schema, decoder, msg, cloud_stamps.setdefault(msg.topic, []))
        elif schema in POSE_SCHEMAS:
            assert schema is not None
            pose = poses.setdefault(msg.topic, PoseTopicInfo(msg.topic, schema))
            pose.count += 1
            try:
                samples = samples_from_message(schema, msg.topic, decoder.decode(msg))
            except MessageDecodeError:
                continue
            for sample in samples:
                if isinstance(sample, TransformSample):
                    tf_edges.setdefault(msg.topic, set()).add(f"{sample.parent}->{sample.child}")
                elif not pose.frames:
                    child = getattr(sample, "child", None)
                    pose.frames = [f"{sample.frame}->{child}" if child else sample.frame]
    # Channels that carried no message still belong in the listing.
    for channel in mcap.topics().values():
        if channel.id not in topics:
            schema_obj = mcap.summary.schemas.get(channel.schema_id) if mcap.summary else None
            topics[channel.id] = TopicInfo(
                channel.topic, schema_obj.name if schema_obj else None, channel.message_encoding
            )
    for topic_name, edges in tf_edges.items():
        poses[topic_name].frames = sorted(edges)
    for cloud in clouds.values():
        stamps = sorted(cloud_stamps[cloud.topic])
        if len(stamps) > 1 and stamps[-1] > stamps[0]:
            cloud.rate_hz = round((len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9), 3)
        if cloud.scans:
            cloud.points_mean = round(cloud.points_mean / cloud.scans, 1)
    info.topics = sorted(topics.values(), key=lambda t: t.topic)
    info.point_cloud_topics = sorted(clouds.values(), key=lambda c: c.topic)
    info.pose_topics = sorted(poses.values(), key=lambda p: p.topic)
    if mcap.damage:
        info.damage = "; ".join(str(d) for d in mcap.damage)
    return info


def _file_size(path: Path) -> int | None:
    """The size of a file that could not be read as a log (it says what the file is: empty,
    cut short, something else); None where there is no regular file to measure."""
    try:
        return path.stat().st_size if path.is_file() else None
    except OSError:
        return None


def _inspect_cloud(
    cloud: CloudTopicInfo, schema: str, decoder: MessageDecoder, msg: Any, stamps: list[int]
) -> None:
    try:
        decoded_msg = decoder.decode(msg)
        stamp, frame_id, points = decode_cloud(schema, decoded_msg)
    except MessageDecodeError as exc:
        cloud.bad_scans += 1
        cloud.first_error = cloud.first_error or f"log time {msg.log_time}: {exc}"
        return
    if not cloud.fields:
        cloud.frame_id = frame_id
        if schema == "foxglove.PointCloud":
            fields = decoded_msg["fields"] if isinstance(decoded_msg, dict) else decoded_msg.fields
            cloud.fields = [str(f["name"] if isinstance(f, dict) else f.name) for f in fields]
        else:
            cloud.fields = [f.name for f in layout_from_pointcloud2(decoded_msg).fields]
    n = points.points.shape[0]
    cloud.points_min = n if cloud.scans == 0 else min(cloud.points_min, n)
    cloud.points_max = max(cloud.points_max, n)
    cloud.points_mean += n
    cloud.nonfinite_points += points.dropped_nonfinite
    cloud.no_return_points += points.dropped_no_return
    cloud.scans += 1
    stamps.append(stamp)

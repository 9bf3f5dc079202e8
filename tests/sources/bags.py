"""Test helpers: an MCAP log rewritten as a rosbag2 SQLite bag or a ROS 1 bag with rosbags' own
writers, messages deserialized and serialized again with its typestore (not copied as bytes)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import yaml
from mcap.reader import make_reader
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
# Noetic's store has common_msgs only; tf2_msgs comes from geometry2.
ROS1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                 "tf2_msgs/msg/TFMessage"))  # fmt: skip


def _messages(src: Path) -> Iterator[tuple[str, str, int, bytes]]:
    with src.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            assert schema is not None and channel.message_encoding == "cdr"
            yield channel.topic, schema.name, message.log_time, message.data


def mcap_to_db3(src: Path, dst: Path, *, split_every: int | None = None) -> Path:
    """``dst`` (a folder) as rosbag2 writes it: metadata.yaml, dst_0.db3, ...; with
    ``split_every``, a new .db3 file after that many messages (what ``--max-bag-size`` does)."""
    parts: list[list[tuple[str, str, int, bytes]]] = [[]]
    for item in _messages(src):
        if split_every is not None and len(parts[-1]) >= split_every:
            parts.append([])
        parts[-1].append(item)
    if len(parts) == 1:
        _write_db3(dst, parts[0])
        return dst
    # rosbags writes one file per bag: write each part as its own bag, then merge the folders.
    dst.mkdir()
    files, topics, count, start, end = [], {}, 0, None, 0
    for k, part in enumerate(parts):
        tmp = dst.parent / f".{dst.name}.{k}"
        _write_db3(tmp, part)
        (tmp / f"{tmp.name}.db3").rename(dst / f"{dst.name}_{k}.db3")
        meta = yaml.safe_load((tmp / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        (tmp / "metadata.yaml").unlink()
        tmp.rmdir()
        files.append(f"{dst.name}_{k}.db3")
        for t in meta["topics_with_message_count"]:
            name = t["topic_metadata"]["name"]
            topics.setdefault(name, {**t, "message_count": 0})["message_count"] += t[
                "message_count"
            ]
        count += meta["message_count"]
        first = meta["starting_time"]["nanoseconds_since_epoch"]
        start = first if start is None else min(start, first)
        end = max(end, first + meta["duration"]["nanoseconds"])
    meta["relative_file_paths"] = files
    meta["files"] = []
    meta["topics_with_message_count"] = list(topics.values())
    meta["message_count"] = count
    meta["starting_time"] = {"nanoseconds_since_epoch": start}
    meta["duration"] = {"nanoseconds": end - (start or 0)}
    text = yaml.safe_dump({"rosbag2_bagfile_information": meta})
    (dst / "metadata.yaml").write_text(text)
    return dst


def _write_db3(dst: Path, messages: list[tuple[str, str, int, bytes]]) -> None:
    with Bag2Writer(dst, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conns = {}
        for topic, msgtype, log_time, raw in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ROS2)
            msg = ROS2.deserialize_cdr(raw, msgtype)
            writer.write(conns[topic], log_time, ROS2.serialize_cdr(msg, msgtype))


def mcap_to_bag(src: Path, dst: Path) -> Path:
    """``dst`` (a .bag file) as ROS 1 would have recorded the same messages."""
    with Bag1Writer(dst) as writer:
        conns = {}
        for topic, msgtype, log_time, raw in _messages(src):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ROS1)
            writer.write(conns[topic], log_time, ROS2.cdr_to_ros1(raw, msgtype))
    return dst

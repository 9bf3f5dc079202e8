"""A rosbag2 (``.db3``) or ROS 1 (``.bag``) log rewritten as an MCAP log, message for message.

Every channel, schema and payload is copied as it is (no decoding): rosbag2 gives a ROS 2
MCAP (``cdr`` / ``ros2msg``), ROS 1 a ROS 1 MCAP (``ros1`` / ``ros1msg``, MCAP's ros1
profile), so the MCAP indexes to the very descriptors the bag does. Log and publish times are
the bag's receive time. Streamed (one message in memory at a time, zstd chunks), and written
under a temporary name that takes the target's only when the copy is complete.
"""

from __future__ import annotations

from pathlib import Path

from mcap.records import Channel
from mcap.writer import CompressionType, Writer

from cvtstream.atomic import AtomicFile, output_error
from cvtstream.errors import SourceError
from cvtstream.sources.datasets import ConvertResult
from cvtstream.sources.discovery import expand_paths
from cvtstream.sources.messages import POINT_CLOUD_SCHEMAS
from cvtstream.sources.rosbag_log import RosbagLog, is_rosbag

__all__ = ["convert_bag"]

_CHUNK_SIZE = 4 * 1024 * 1024


def _bag_path(src: Path) -> Path:
    """The bag ``src`` names: a ``.bag``, a rosbag2 folder, or one of its ``.db3`` files."""
    logs, missing = expand_paths([src])
    if missing:
        raise missing[0]
    bags = [log.path for log in logs if is_rosbag(log.path)]
    if len(logs) != 1 or len(bags) != 1:
        raise SourceError(
            src, "not one bag: give a ROS 1 .bag file or a rosbag2 folder (metadata.yaml, .db3)"
        )
    return bags[0]


def convert_bag(src: str | Path, out: str | Path) -> ConvertResult:
    """Copy the bag ``src`` into the MCAP log ``out``; ``scans`` counts its point clouds.

    An unreadable bag raises :class:`SourceError` and leaves no output; a bag damaged part-way
    is copied up to the damage, which ``damage`` reports.
    """
    bag = RosbagLog(_bag_path(Path(src)))
    out_path = Path(out)
    schemas = bag.summary.schemas
    written_schemas: dict[int, int] = {}
    written_channels: dict[int, int] = {}
    messages = clouds = 0
    target = AtomicFile(out_path)
    try:
        writer = Writer(target.file, chunk_size=_CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start(profile="ros1" if bag.kind == "rosbag1" else "ros2", library="cvtstream")

        def channel_id(channel: Channel) -> int:
            if channel.id not in written_channels:
                schema = schemas.get(channel.schema_id)
                if schema is not None and schema.id not in written_schemas:
                    written_schemas[schema.id] = writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                written_channels[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    0 if schema is None else written_schemas[schema.id],
                )
            return written_channels[channel.id]

        for msg in bag.messages():
            writer.add_message(
                channel_id(msg.channel),
                log_time=msg.log_time,
                data=bytes(msg.data),
                publish_time=msg.publish_time,
                sequence=messages,
            )
            messages += 1
            clouds += msg.schema is not None and msg.schema.name in POINT_CLOUD_SCHEMAS
        for channel in bag.summary.channels.values():  # connections without messages belong too
            channel_id(channel)
        writer.finish()  # type: ignore[no-untyped-call]
    except OSError as exc:
        target.abort()
        raise output_error(out_path, exc) from exc
    except BaseException:
        target.abort()
        raise
    finally:
        bag.close()
    target.commit()
    return ConvertResult(
        out_path,
        scans=clouds,
        with_pose=0,
        without_pose=0,
        messages=messages,
        damage=[str(d) for d in bag.damage],
    )

"""rosbag2 (SQLite ``.db3``) and ROS 1 ``.bag`` logs, read through the interface of McapLog.

A bag is opened with the ``rosbags`` library and presented as MCAP would present it: one
:class:`~mcap.records.Channel` per connection, one :class:`~mcap.records.Schema` per message
type, and :class:`LogMessage` records carrying the raw serialized bytes. Decoding then goes
through the same :class:`~cvtstream.sources.messages.MessageDecoder` as MCAP, so a bag and the
MCAP it was made from give the same scans, bit for bit:

* rosbag2 messages are CDR: channel encoding ``cdr``, schema ``ros2msg`` with the definition the
  bag stores (rosbag2 >= Iron); a bag without stored definitions (Humble and older) or with
  IDL ones gets them generated from rosbags' typestore (``Stores.LATEST``). A type the
  typestore does not know keeps no definition: its messages fail to decode, one problem each.
* ROS 1 messages are ROS 1 serialized: channel encoding ``ros1``, schema ``ros1msg`` named
  the ROS 1 way (``sensor_msgs/PointCloud2``) with the definition text the bag stores.

What a bag is (see :mod:`~cvtstream.sources.discovery`): a rosbag2 folder (``metadata.yaml``
beside its ``NAME_0.db3, NAME_1.db3, ...`` split files) is one log, read part after part; a
``.db3`` alone (no ``metadata.yaml``) is read as the storage file it is; a ``.bag`` is one log.

Memory stays bounded: rosbag2 messages come from an SQLite cursor in time order; a ROS 1 bag's
index (about 40 bytes per message) is held and one chunk is decompressed at a time. A bag that
cannot be opened raises :class:`~cvtstream.errors.SourceError` naming it; one that fails while
being read records :class:`~cvtstream.sources.mcap_log.Damage` (reading stops there), as a
damaged MCAP does.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from mcap.records import Channel, Schema, Statistics

from cvtstream.errors import SourceError
from cvtstream.sources.mcap_log import ChunkSpan, Damage, LogMessage, Summary

__all__ = ["BAG_SUFFIX", "DB3_SUFFIX", "RosbagLog", "is_rosbag", "is_rosbag2_folder"]

log = logging.getLogger("cvtstream.sources")

BAG_SUFFIX = ".bag"
DB3_SUFFIX = ".db3"
_ROSBAG2_STORAGE = (DB3_SUFFIX, DB3_SUFFIX + ".zstd")


def is_rosbag2_folder(path: Path) -> bool:
    """A rosbag2 SQLite bag: a folder with ``metadata.yaml`` and its ``.db3`` files.

    rosbag2 folders of MCAP files are not: their ``.mcap`` parts are read as MCAP logs.
    """
    try:
        return (path / "metadata.yaml").is_file() and any(
            p.name.endswith(_ROSBAG2_STORAGE) for p in path.iterdir()
        )
    except OSError:
        return False


def is_rosbag(path: Path) -> bool:
    """Whether ``path`` is read by :class:`RosbagLog` rather than as MCAP."""
    if path.is_dir():
        return is_rosbag2_folder(path)
    return path.suffix in (BAG_SUFFIX, DB3_SUFFIX)


def _reason(exc: BaseException) -> str:
    """rosbags' and SQLite's messages, without the file name they sometimes repeat."""
    text = str(exc).strip() or type(exc).__name__
    return text.rstrip(".")


class RosbagLog:
    """One rosbag2 or ROS 1 bag, with the reading interface of
    :class:`~cvtstream.sources.mcap_log.McapLog` (``summary``, ``topics()``, ``messages()``,
    ``damage``), so every reader of logs takes either.

    The summary is built from the bag's own index (connections, message counts, time span):
    ``mode`` is ``indexed``; ``chunk_spans()`` gives the bag as one span (indexed as one part).
    """

    def __init__(self, path: str | Path) -> None:
        self._reader: Any = None
        self.path = Path(path)
        self.kind = "rosbag1" if self.path.suffix == BAG_SUFFIX else "rosbag2"
        self.size = _size(self.path)
        self.damage: list[Damage] = []
        self.summary_problem: str | None = None
        self.mode = "indexed"
        try:
            self._reader = self._open()
        except SourceError:
            raise
        except Exception as exc:  # ReaderError, apsw's SQLite errors, OSError, YAML, ...
            raise SourceError(self.path, f"unreadable {self._what}: {_reason(exc)}") from exc
        self.summary = self._summary()

    @property
    def _what(self) -> str:
        return "ROS 1 bag" if self.kind == "rosbag1" else "rosbag2 bag"

    def _open(self) -> Any:
        if not self.path.exists():
            raise SourceError(self.path, "no such file or folder")
        if self.path.is_file() and self.size == 0:
            raise SourceError(self.path, f"empty file (0 bytes), not a {self._what}")
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            raise SourceError(self.path, "folder without metadata.yaml, not a rosbag2 bag")
        if self.kind == "rosbag1":
            from rosbags.rosbag1 import Reader as Reader1

            reader: Any = Reader1(self.path)
        else:
            from rosbags.rosbag2 import Reader as Reader2

            reader = Reader2(self.path)
        reader.open()
        return reader

    def close(self) -> None:
        """Release the bag's file handles (also done when the object is collected)."""
        reader, self._reader = self._reader, None
        if reader is not None:
            try:
                reader.close()
            except Exception as exc:  # closing a half-broken bag must not hide the real error
                log.debug("%s: closing: %s", self.path, exc)

    def __del__(self) -> None:
        self.close()

    def _summary(self) -> Summary:
        summary = Summary()
        schema_ids: dict[tuple[str, str, bytes], int] = {}
        counts: dict[int, int] = {}
        definitions = _Definitions()
        for conn in self._reader.connections:
            name, encoding, text = (
                _ros1_schema(conn) if self.kind == "rosbag1" else definitions.ros2(conn)
            )
            key = (name, encoding, text)
            if key not in schema_ids:
                schema_ids[key] = len(schema_ids) + 1
                summary.schemas[schema_ids[key]] = Schema(
                    id=schema_ids[key], name=name, encoding=encoding, data=text
                )
            summary.channels[conn.id] = Channel(
                id=conn.id,
                topic=conn.topic,
                message_encoding="ros1" if self.kind == "rosbag1" else "cdr",
                metadata={},
                schema_id=schema_ids[key],
            )
            counts[conn.id] = max(int(conn.msgcount), 0)
        total = sum(counts.values())
        start, end = (self._reader.start_time, self._reader.end_time - 1) if total else (0, 0)
        summary.statistics = Statistics(
            message_count=total,
            schema_count=len(summary.schemas),
            channel_count=len(summary.channels),
            attachment_count=0,
            metadata_count=0,
            chunk_count=0,
            message_start_time=start,
            message_end_time=end,
            channel_message_counts=counts,
        )
        return summary

    def topics(self) -> dict[int, Channel]:
        """The bag's connections, as channels."""
        return dict(self.summary.channels)

    def chunk_spans(self) -> list[ChunkSpan] | None:
        """The whole bag as one span with its message counts per topic: a bag is indexed as
        one part, and a time window is read from its start (so ``seq`` counts from there)."""
        stats = self.summary.statistics
        if stats is None or not stats.message_count:
            return []
        counts: dict[str, int] = {}
        for channel_id, n in stats.channel_message_counts.items():
            topic = self.summary.channels[channel_id].topic
            counts[topic] = counts.get(topic, 0) + n
        span = ChunkSpan(stats.message_start_time, stats.message_end_time, 0, self.size, counts)
        return [span]

    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[LogMessage]:
        """Messages with ``start_ns <= log_time < end_ns`` on ``topics`` (all when None), in
        log-time order (the bag's receive time is the log time); a failure part-way is
        recorded in ``damage`` and ends the iteration."""
        self.damage = []
        if self._reader is None:
            self._reader = self._open()
        wanted = None if topics is None else set(topics)
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        channels, schemas = self.summary.channels, self.summary.schemas
        count = 0
        last: int | None = None
        source = self._reader.messages(connections=conns, start=start_ns, stop=end_ns)
        while True:
            try:
                item = next(source)
            except StopIteration:
                break
            except Exception as exc:  # a damaged page, chunk or record: what came before stands
                where = f"after {count} messages" + ("" if last is None else f" (log time {last})")
                self.damage.append(
                    Damage(None, f"{self._what} damaged {where}: {_reason(exc)}", stopped=True)
                )
                break
            conn, timestamp, data = item
            channel = channels[conn.id]
            count += 1
            last = int(timestamp)
            yield LogMessage(
                channel=channel,
                schema=schemas.get(channel.schema_id),
                log_time=last,
                publish_time=last,
                sequence=0,
                data=memoryview(data),
            )


def _size(path: Path) -> int:
    """Bytes on disk: the file, or a rosbag2 folder's files together."""
    try:
        if path.is_dir():
            return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
        return path.stat().st_size
    except OSError as exc:
        raise SourceError(path, f"cannot read: {exc.strerror or exc}") from exc


def _ros1_schema(conn: Any) -> tuple[str, str, bytes]:
    """ROS 1 names and text, as MCAP's ros1 profile has them (rosbags renames types the ROS 2
    way when it reads a bag: ``sensor_msgs/msg/PointCloud2`` back to
    ``sensor_msgs/PointCloud2``)."""
    from rosbags.typesys.msg import denormalize_msgtype

    return denormalize_msgtype(conn.msgtype), "ros1msg", conn.msgdef.data.encode()


class _Definitions:
    """ros2msg definitions of rosbag2 connections: the stored one, else the typestore's."""

    def __init__(self) -> None:
        self._store: Any = None

    def ros2(self, conn: Any) -> tuple[str, str, bytes]:
        from rosbags.interfaces import MessageDefinitionFormat

        if conn.msgdef.format == MessageDefinitionFormat.MSG and conn.msgdef.data:
            return conn.msgtype, "ros2msg", conn.msgdef.data.encode()
        if self._store is None:
            from rosbags.typesys import Stores, get_typestore

            self._store = get_typestore(Stores.LATEST)
        try:
            text, _ = self._store.generate_msgdef(conn.msgtype, ros_version=2)
        except Exception:  # a type the typestore does not know: no definition to decode with
            if conn.msgdef.format == MessageDefinitionFormat.IDL:
                return conn.msgtype, "ros2idl", conn.msgdef.data.encode()
            return conn.msgtype, "ros2msg", b""
        return conn.msgtype, "ros2msg", str(text).encode()

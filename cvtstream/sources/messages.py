"""Message payload decoding by encoding: ROS 2 CDR, ROS 1, protobuf and JSON.

The mcap support packages do the work; this module only picks one per channel and turns
their many failure modes into :class:`MessageDecodeError`. One instance per log: the
packages cache decoders by schema id, and ids are only unique within a file.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any, cast

from mcap.records import Schema

from cvtstream.errors import MessageDecodeError
from cvtstream.sources.mcap_log import LogMessage
from cvtstream.sources.pointcloud import (
    DecodedPoints,
    decode_foxglove_pointcloud,
    decode_pointcloud2,
)
from cvtstream.sources.rostime import stamp_ns

POINT_CLOUD_SCHEMAS = frozenset(
    {"sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2", "foxglove.PointCloud"}
)

Decoder = Callable[[bytes], Any]


def _json_decoder(data: bytes) -> Any:
    return json.loads(data)


class MessageDecoder:
    """Decodes the payload of any message whose encoding one of the mcap packages knows.

    ROS 2 PointCloud2 takes a fast path (:func:`read_pointcloud2_cdr`): its ``data`` stays a
    view into the decompressed chunk instead of being copied twice on the way to numpy.
    """

    def __init__(self) -> None:
        self._factories: list[Any] | None = None
        self._by_channel: dict[int, Decoder] = {}

    def _decoder_for(self, message_encoding: str, schema: Schema | None) -> Decoder:
        if message_encoding == "json":
            return _json_decoder
        if self._factories is None:  # imported on first use: protobuf alone costs ~50 ms
            from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
            from mcap_ros1.decoder import DecoderFactory as Ros1Factory
            from mcap_ros2.decoder import DecoderFactory as Ros2Factory

            self._factories = [Ros2Factory(), Ros1Factory(), ProtobufFactory()]
        for factory in self._factories:
            decoder = factory.decoder_for(message_encoding, schema)
            if decoder is not None:
                return cast(Decoder, decoder)
        schema_text = f"{schema.name} ({schema.encoding})" if schema else "no schema"
        raise MessageDecodeError(f"no decoder for encoding {message_encoding!r} with {schema_text}")

    def decode(self, msg: LogMessage) -> Any:
        if (
            msg.schema is not None
            and msg.schema.name == "sensor_msgs/msg/PointCloud2"
            and msg.channel.message_encoding == "cdr"
        ):
            fast = read_pointcloud2_cdr(msg.data)
            if fast is not None:
                return fast
        decoder = self._by_channel.get(msg.channel.id)
        if decoder is None:
            try:
                decoder = self._decoder_for(msg.channel.message_encoding, msg.schema)
            except MessageDecodeError:
                raise
            except Exception as exc:  # schema text the support package cannot parse
                raise MessageDecodeError(f"cannot build a decoder for the schema: {exc}") from exc
            self._by_channel[msg.channel.id] = decoder
        try:
            return decoder(bytes(msg.data))
        except Exception as exc:  # truncated CDR, bad protobuf, invalid JSON, ...
            detail = str(exc) or type(exc).__name__
            raise MessageDecodeError(f"payload does not decode: {detail}") from exc


class _CdrCursor:
    """Reads CDR primitives with their alignment (relative to the 4-byte encapsulation header)."""

    def __init__(self, data: memoryview) -> None:
        if len(data) < 4 or data[1] > 3:
            raise ValueError("no CDR encapsulation header")
        self.data = data
        self.endian = "<" if data[1] & 1 else ">"  # CDR_LE = 1, PL_CDR_LE = 3
        self.pos = 4

    def u32(self) -> int:
        self.pos += -(self.pos - 4) % 4
        (value,) = struct.unpack_from(self.endian + "I", self.data, self.pos)
        self.pos += 4
        return int(value)

    def u8(self) -> int:
        value = self.data[self.pos]
        self.pos += 1
        return int(value)

    def take(self, n: int) -> memoryview:
        if n > len(self.data) - self.pos:
            raise ValueError(f"sequence of {n} bytes runs past the message end")
        view = self.data[self.pos : self.pos + n]
        self.pos += n
        return view

    def string(self) -> str:
        return bytes(self.take(self.u32())).rstrip(b"\0").decode("utf-8")


def read_pointcloud2_cdr(data: memoryview) -> SimpleNamespace | None:
    """A ROS 2 PointCloud2 with ``data`` as a view of the payload; None if it does not fit.

    None (not an error) lets the generic decoder try, so an unusual schema variant is never
    misread: the parse must consume the payload exactly (up to CDR's final padding).
    """
    try:
        cur = _CdrCursor(data)
        sec, nanosec = cur.u32(), cur.u32()
        frame_id = cur.string()
        height, width = cur.u32(), cur.u32()
        fields = []
        for _ in range(cur.u32()):
            name = cur.string()
            offset = cur.u32()
            datatype = cur.u8()
            count = cur.u32()
            fields.append(SimpleNamespace(name=name, offset=offset, datatype=datatype, count=count))
        is_bigendian = bool(cur.u8())
        point_step, row_step = cur.u32(), cur.u32()
        payload = cur.take(cur.u32())
        is_dense = bool(cur.u8())
    except (ValueError, IndexError, struct.error, UnicodeDecodeError):
        return None
    if len(data) - cur.pos > 3:
        return None
    if sec >= 2**31:  # int32 in builtin_interfaces/Time
        sec -= 2**32
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=frame_id),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=is_bigendian,
        point_step=point_step,
        row_step=row_step,
        data=payload,
        is_dense=is_dense,
    )


def decode_cloud(schema_name: str, msg: Any) -> tuple[int, str, DecodedPoints]:
    """(header stamp, frame id, points) of a decoded PointCloud2 or foxglove.PointCloud."""
    try:
        if schema_name == "foxglove.PointCloud":
            if isinstance(msg, dict):
                stamp, frame_id = stamp_ns(msg.get("timestamp")), str(msg.get("frame_id", ""))
            else:
                stamp, frame_id = stamp_ns(msg.timestamp), str(msg.frame_id)
            return stamp, frame_id, decode_foxglove_pointcloud(msg)
        header = msg.header
        return stamp_ns(header.stamp), str(header.frame_id), decode_pointcloud2(msg)
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise MessageDecodeError(f"not a usable {schema_name}: {exc}") from exc

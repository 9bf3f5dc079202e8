"""Message payload decoding by encoding: ROS 2 CDR, ROS 1, protobuf and JSON.

The mcap support packages do the work; this module only picks one per channel and turns
their many failure modes into :class:`MessageDecodeError`. One instance per log: the
packages cache decoders by schema id, and ids are only unique within a file.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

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
    """Decodes the payload of any message whose encoding one of the mcap packages knows."""

    def __init__(self) -> None:
        from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
        from mcap_ros1.decoder import DecoderFactory as Ros1Factory
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        self._factories = (Ros2Factory(), Ros1Factory(), ProtobufFactory())
        self._by_channel: dict[int, Decoder] = {}

    def _decoder_for(self, message_encoding: str, schema: Schema | None) -> Decoder:
        if message_encoding == "json":
            return _json_decoder
        for factory in self._factories:
            decoder = factory.decoder_for(message_encoding, schema)
            if decoder is not None:
                return decoder
        schema_text = f"{schema.name} ({schema.encoding})" if schema else "no schema"
        raise MessageDecodeError(f"no decoder for encoding {message_encoding!r} with {schema_text}")

    def decode(self, msg: LogMessage) -> Any:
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

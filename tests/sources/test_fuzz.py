"""Hostile input: mutated MCAP logs and CDR payloads never hang, never allocate without bound
and never raise anything but the project's own errors.

The container fuzz mutates small real logs (three compressions, several chunks, poses and
clouds) and reads them the way indexing does, through :class:`ScanReader`, which must report
every problem instead of raising. The payload fuzz feeds mutated PointCloud2 CDR to the
message decoder and the cloud decoder, which may raise only :class:`MessageDecodeError`.
Limits and example counts: ``tests/faults.py``.
"""

from __future__ import annotations

import struct
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cvtstream.errors import MessageDecodeError
from cvtstream.sources.mcap_log import LogMessage, McapLog
from cvtstream.sources.messages import MessageDecoder, decode_cloud
from cvtstream.sources.scans import ScanReader
from cvtstream.sources.session_writer import SessionWriter
from tests.faults import EXAMPLES, Mutation, mutate, mutations, one_example

FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


def _seed_log(path: Path, compression: str) -> bytes:
    rng = np.random.default_rng(3)
    with SessionWriter(path, chunk_size=1500, compression=compression) as writer:
        for k in range(6):
            pose = np.eye(4)
            pose[:3, 3] = (k, 0.5 * k, 0.0)
            points = rng.normal(0, 10, size=(30, 4)).astype(np.float32)
            writer.write_scan(1_700_000_000_000_000_000 + k * 100_000_000, points, pose)
    return path.read_bytes()


@pytest.fixture(scope="module")
def seeds() -> Iterator[dict[str, bytes]]:
    with tempfile.TemporaryDirectory() as tmp:
        yield {c: _seed_log(Path(tmp) / f"{c}.mcap", c) for c in ("zstd", "lz4", "none")}


def read_like_indexing(path: Path) -> int:
    """Every scan the index run would make of ``path``; raises only on a bug."""
    reader = ScanReader([path])
    scans = 0
    for scan in reader:
        assert np.isfinite(scan.points[:, :3]).all()
        scans += 1
    assert len(reader.report.logs) + len(reader.report.missing) == 1
    return scans


@FUZZ
@given(compression=st.sampled_from(["zstd", "lz4", "none"]), changes=mutations)
def test_mutated_logs_are_read_or_reported_never_crash(
    seeds: dict[str, bytes],
    bounded: None,
    tmp_path: Path,
    compression: str,
    changes: list[Mutation],
) -> None:
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(mutate(seeds[compression], changes))
    with one_example("mcap container"):
        assert read_like_indexing(path) <= 6


def test_the_seed_logs_read_whole(seeds: dict[str, bytes], tmp_path: Path) -> None:
    for compression, data in seeds.items():
        path = tmp_path / f"{compression}.mcap"
        path.write_bytes(data)
        log = McapLog(path)
        assert log.mode == "indexed" and len(log.summary.chunk_indexes) >= 3  # type: ignore[union-attr]
        assert read_like_indexing(path) == 6


def _cloud_messages(data: bytes, tmp: Path) -> list[LogMessage]:
    path = tmp / "clouds.mcap"
    path.write_bytes(data)
    return [m for m in McapLog(path).messages() if m.topic == "/points"]


@settings(FUZZ, max_examples=2 * EXAMPLES)
@given(which=st.integers(0, 5), changes=mutations, fast=st.booleans())
def test_mutated_pointcloud2_payloads_raise_only_decode_errors(
    seeds: dict[str, bytes],
    bounded: None,
    tmp_path: Path,
    which: int,
    changes: list[Mutation],
    fast: bool,
) -> None:
    msg = _cloud_messages(seeds["none"], tmp_path)[which]
    payload = memoryview(mutate(bytes(msg.data), changes))
    schema = msg.schema
    assert schema is not None
    if not fast:  # past the fast path: the generic CDR decoder of mcap-ros2-support
        schema = type(schema)(id=schema.id, name=schema.name + "_", encoding=schema.encoding,
                              data=schema.data)  # fmt: skip
    hostile = LogMessage(msg.channel, schema, msg.log_time, msg.publish_time, msg.sequence, payload)
    with one_example("PointCloud2 payload"):
        try:
            decoded = MessageDecoder().decode(hostile)
            _, _, points = decode_cloud("sensor_msgs/msg/PointCloud2", decoded)
        except MessageDecodeError:
            return
        assert np.isfinite(points.points[:, :3]).all()


def test_a_cloud_claiming_4_gib_of_points_is_refused_not_allocated(
    seeds: dict[str, bytes], bounded: None, tmp_path: Path
) -> None:
    msg = _cloud_messages(seeds["none"], tmp_path)[0]
    payload = bytearray(msg.data)
    # The uint8[] data length sits just before the points: 30 points x 16 bytes.
    at = bytes(payload).rfind(struct.pack("<I", 30 * 16))
    payload[at : at + 4] = struct.pack("<I", 2**32 - 1)
    hostile = LogMessage(msg.channel, msg.schema, 0, 0, 0, memoryview(bytes(payload)))
    with pytest.raises(MessageDecodeError):
        decode_cloud("sensor_msgs/msg/PointCloud2", MessageDecoder().decode(hostile))

"""The container reader against the 416 conformance files and damage made here."""

from __future__ import annotations

import json
import os
import struct
import tracemalloc
from pathlib import Path

import pytest
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

from cvtstream.errors import NotMcapError
from cvtstream.sources.mcap_log import MAGIC, McapLog
from cvtstream.testing.damage import no_summary, recompute_summary_crc
from tests.conftest import DATA, shared_path

CONFORMANCE = sorted((DATA / "mcap-conformance").glob("*/*.mcap"))


def _expected_messages(mcap_path: Path) -> list[tuple[int, int, bytes]]:
    records = json.loads(mcap_path.with_suffix(".json").read_text())["records"]
    out = []
    for record in records:
        if record["type"] == "Message":
            fields = dict(record["fields"])
            data = bytes(int(b) for b in fields["data"])
            out.append((int(fields["channel_id"]), int(fields["log_time"]), data))
    return out


def test_conformance_suite_is_complete() -> None:
    shared_path("data", "mcap-conformance")
    assert len(CONFORMANCE) == 416


@pytest.mark.parametrize("path", CONFORMANCE, ids=lambda p: p.stem)
def test_conformance_file_reads_every_message(path: Path) -> None:
    log = McapLog(path)
    got = [(m.channel.id, m.log_time, bytes(m.data)) for m in log.messages()]
    expected = _expected_messages(path)
    assert sorted(got) == sorted(expected)
    assert log.damage == []


def test_indexed_conformance_files_come_in_log_time_order() -> None:
    shared_path("data", "mcap-conformance")
    indexed = 0
    for path in CONFORMANCE:
        log = McapLog(path)
        if log.mode != "indexed":
            continue
        indexed += 1
        times = [m.log_time for m in log.messages()]
        assert times == sorted(times), path.name
    assert indexed > 50  # the suite has many indexed variants; the fast path must be used


def _write_log(
    path: Path,
    n: int = 50,
    *,
    chunk_size: int = 4096,
    payload: int = 300,
    compression: CompressionType = CompressionType.ZSTD,
) -> None:
    with path.open("wb") as f:
        writer = Writer(f, chunk_size=chunk_size, compression=compression)
        writer.start()
        schema = writer.register_schema("test/Blob", "jsonschema", b"{}")
        channel = writer.register_channel("/blob", "json", schema)
        for i in range(n):
            body = json.dumps({"i": i, "pad": os.urandom(payload).hex()}).encode()
            writer.add_message(channel, log_time=i * 1000, data=body, publish_time=i * 1000)
        writer.finish()


def _indices(log: McapLog) -> list[int]:
    return [json.loads(bytes(m.data))["i"] for m in log.messages()]


def test_clean_log_is_indexed_and_ordered(tmp_path: Path) -> None:
    path = tmp_path / "clean.mcap"
    _write_log(path)
    log = McapLog(path)
    assert log.mode == "indexed"
    assert _indices(log) == list(range(50))
    assert log.damage == []


def test_time_and_topic_filters(tmp_path: Path) -> None:
    path = tmp_path / "clean.mcap"
    _write_log(path)
    log = McapLog(path)
    assert [m.log_time for m in log.messages(start_ns=10_000, end_ns=13_000)] == [
        10_000,
        11_000,
        12_000,
    ]
    assert list(log.messages(topics=["/other"])) == []


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.5, 0.8, 0.97])
def test_truncated_log_salvages_every_intact_chunk(tmp_path: Path, fraction: float) -> None:
    path = tmp_path / "full.mcap"
    _write_log(path)
    clean = McapLog(path)
    assert clean.summary is not None
    data = path.read_bytes()
    cut_at = int(len(data) * fraction)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:cut_at])
    intact = [
        c for c in clean.summary.chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut_at
    ]
    last_time = max((c.message_end_time for c in intact), default=-1)
    log = McapLog(cut)
    assert log.mode == "stream"
    expected = [i for i in range(50) if i * 1000 <= last_time]
    assert _indices(log) == expected
    assert len(log.damage) == 1
    assert "truncated" in log.damage[0].reason or "remain" in log.damage[0].reason
    # Reading stops early only when the cut fell inside the data section.
    assert log.damage[0].stopped == (len(expected) < 50)


def test_flipped_bytes_in_a_chunk_lose_only_that_chunk(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    _write_log(path)
    clean = McapLog(path)
    assert clean.summary is not None
    chunks = sorted(clean.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    middle = victim.chunk_start_offset + victim.chunk_length // 2
    for i in range(middle, middle + 8):
        data[i] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    log = McapLog(bad)
    got = _indices(log)
    assert len(log.damage) == 1
    assert log.damage[0].offset == victim.chunk_start_offset
    assert not log.damage[0].stopped
    assert 0 < len(got) < 50
    assert got == sorted(got)
    # every other chunk survives: the loss is at most the victim's share of messages
    assert 50 - len(got) <= 50 // len(chunks) + 2


def _chunks(path: Path) -> list[ChunkIndex]:
    log = McapLog(path)
    assert log.summary is not None
    return sorted(log.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


@pytest.mark.parametrize("field", ["opcode", "length"])
def test_damaged_chunk_header_is_read_by_a_crc_checked_summary(tmp_path: Path, field: str) -> None:
    path = tmp_path / "full.mcap"
    _write_log(path)
    victim = _chunks(path)[3]
    data = bytearray(path.read_bytes())
    at = victim.chunk_start_offset + (0 if field == "opcode" else 4)
    data[at] ^= 0x10  # one flipped bit
    bad = tmp_path / "header.mcap"
    bad.write_bytes(bytes(data))
    log = McapLog(bad)
    assert log.mode == "indexed"
    assert _indices(log) == list(range(50))  # the body has its own CRC: nothing is lost
    assert [(d.offset, d.stopped) for d in log.damage] == [(victim.chunk_start_offset, False)]
    assert "header damaged" in log.damage[0].reason


def test_summary_with_a_valid_crc_but_wrong_offsets_is_not_trusted(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    _write_log(path)
    data = bytearray(path.read_bytes())
    for chunk in _chunks(path):  # every chunk index 1 byte off, CRC recomputed: a buggy writer
        needle = struct.pack("<QQ", chunk.chunk_start_offset, chunk.chunk_length)
        at = bytes(data).rfind(needle)
        data[at : at + 8] = struct.pack("<Q", chunk.chunk_start_offset + 1)
    recompute_summary_crc(data)
    liar = tmp_path / "liar.mcap"
    liar.write_bytes(bytes(data))
    log = McapLog(liar)
    assert log.mode == "stream"
    assert _indices(log) == list(range(50))
    assert len(log.damage) == 1 and "summary" in log.damage[0].reason


@pytest.mark.parametrize("claim", [1 << 40, 1 << 62, 7])
def test_corrupt_record_length_without_summary_skips_to_the_next_chunk(
    tmp_path: Path, claim: int
) -> None:
    path = tmp_path / "full.mcap"
    _write_log(path)
    chunks = _chunks(path)
    victim = chunks[3]
    data = no_summary(bytearray(path.read_bytes()))
    struct.pack_into("<Q", data, victim.chunk_start_offset + 1, claim)
    bad = tmp_path / "length.mcap"
    bad.write_bytes(bytes(data))
    log = McapLog(bad)
    assert log.mode == "stream"
    got = _indices(log)
    lost = {
        i for i in range(50) if victim.message_start_time <= i * 1000 <= victim.message_end_time
    }
    assert got == [i for i in range(50) if i not in lost]  # only the victim chunk is lost
    assert [(d.offset, d.stopped) for d in log.damage] == [(victim.chunk_start_offset, False)]
    assert f"next chunk at byte {chunks[4].chunk_start_offset}" in log.damage[0].reason


def test_losing_the_chunk_that_defines_the_channels_is_reported_once_more(
    tmp_path: Path,
) -> None:
    path = tmp_path / "full.mcap"
    _write_log(path)
    first, second = _chunks(path)[:2]
    data = no_summary(bytearray(path.read_bytes()))
    struct.pack_into("<Q", data, first.chunk_start_offset + 1, 1 << 60)
    bad = tmp_path / "orphans.mcap"
    bad.write_bytes(bytes(data))
    log = McapLog(bad)
    assert list(log.messages()) == []  # without their Channel records nothing can be decoded
    assert [d.offset for d in log.damage] == [first.chunk_start_offset, second.chunk_start_offset]
    assert "messages from here on are on channels never defined" in log.damage[1].reason


def test_lz4_chunk_that_expands_past_its_stated_size_is_damage(tmp_path: Path) -> None:
    path = tmp_path / "lz4.mcap"
    with path.open("wb") as f:
        writer = Writer(f, chunk_size=1 << 20, compression=CompressionType.LZ4)
        writer.start()
        schema = writer.register_schema("test/Blob", "jsonschema", b"{}")
        channel = writer.register_channel("/blob", "json", schema)
        for i in range(5):
            writer.add_message(channel, log_time=i, data=b'{"i": %d}' % i, publish_time=i)
        writer.finish()
    (chunk,) = _chunks(path)
    data = bytearray(path.read_bytes())
    # Lower the stated uncompressed size (and drop its CRC): the frame now holds more.
    fixed = chunk.chunk_start_offset + 9
    struct.pack_into("<QI", data, fixed + 16, chunk.uncompressed_size - 10, 0)
    bad = tmp_path / "bomb.mcap"
    bad.write_bytes(bytes(no_summary(data)))
    log = McapLog(bad)
    assert list(log.messages()) == []
    assert [d.reason for d in log.damage] == [
        f"Chunk decompressed to {chunk.uncompressed_size - 9} bytes, header says "
        f"{chunk.uncompressed_size - 10}"
    ]


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
def test_a_chunk_claiming_far_more_than_it_holds_costs_only_what_it_holds(
    tmp_path: Path, compression: CompressionType
) -> None:
    path = tmp_path / "claims.mcap"
    _write_log(path, n=5, compression=compression)
    chunk = _chunks(path)[0]
    data = bytearray(path.read_bytes())
    # State 2 GiB - 1 uncompressed (within the record limit), CRC off, no summary to check it.
    struct.pack_into("<QI", data, chunk.chunk_start_offset + 9 + 16, (1 << 31) - 1, 0)
    bad = tmp_path / "liar.mcap"
    bad.write_bytes(bytes(no_summary(data)))
    log = McapLog(bad)
    tracemalloc.start()
    try:
        got = list(log.messages())
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 32 << 20  # what the chunk holds, not what it claims
    assert len(got) < 5
    assert any("header says 2147483647" in d.reason for d in log.damage)


def test_garbage_after_the_data_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    _write_log(path)
    data = path.read_bytes()
    # Drop the summary/footer and append junk where the next record would start.
    log = McapLog(path)
    assert log.summary is not None
    data_end = min(c.chunk_start_offset for c in log.summary.chunk_indexes)
    last = max(log.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(data[: last.chunk_start_offset + last.chunk_length] + b"\x00garbage!" * 10)
    assert data_end > 0
    salvaged = McapLog(junk)
    assert _indices(salvaged) == list(range(50))
    assert salvaged.damage and salvaged.damage[-1].stopped


def test_summary_that_lies_falls_back_to_streaming(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    _write_log(path, n=20)
    data = bytearray(path.read_bytes())
    log = McapLog(path)
    assert log.summary is not None
    first = min(c.chunk_start_offset for c in log.summary.chunk_indexes)
    # Point the first chunk index 3 bytes off: find its encoded offset in the summary.
    needle = struct.pack("<QQ", first, log.summary.chunk_indexes[0].chunk_length)
    at = bytes(data).rfind(needle)
    assert at > 0
    data[at : at + 8] = struct.pack("<Q", first + 3)
    liar = tmp_path / "liar.mcap"
    liar.write_bytes(bytes(data))
    lied = McapLog(liar)
    # The summary CRC catches the edit; either way the index is not trusted.
    assert lied.mode == "stream"
    assert _indices(lied) == list(range(20))
    assert lied.damage and "summary" in lied.damage[0].reason


def test_record_claiming_huge_length_is_refused_not_allocated(tmp_path: Path) -> None:
    bad = tmp_path / "huge.mcap"
    bad.write_bytes(MAGIC + struct.pack("<BQ", 0x01, 1 << 60) + b"\x00" * 32)
    log = McapLog(bad)
    assert list(log.messages()) == []
    assert log.damage[-1].stopped
    assert "claims" in log.damage[-1].reason


def test_empty_and_non_mcap_files_raise_clear_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(NotMcapError, match="empty"):
        McapLog(empty)
    text = tmp_path / "notes.mcap"
    text.write_text("this is not a log\n")
    with pytest.raises(NotMcapError, match="not an MCAP file") as info:
        McapLog(text)
    assert str(text) in str(info.value)
    with pytest.raises(NotMcapError, match="directory"):
        McapLog(tmp_path)


@pytest.mark.parametrize(
    "name",
    sorted(p.name for p in (DATA / "rosbag2").glob("*.mcap")) or ["missing"],
)
def test_rosbag2_written_files_read_like_the_mcap_package(name: str) -> None:
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    path = shared_path("data", "rosbag2", name)
    with path.open("rb") as f:
        expected = sum(1 for r in StreamReader(f).records if isinstance(r, Message))
    log = McapLog(path)
    assert sum(1 for _ in log.messages()) == expected
    assert log.damage == []


def test_damage_log_reports_orphans_once_where_the_first_was() -> None:
    from cvtstream.sources.mcap_log.damage import Damage, DamageLog

    found: list[Damage] = []
    damage = DamageLog(found)
    damage.orphan(120)
    damage.report(300, "Chunk CRC mismatch (corrupt data)", stopped=False)
    damage.orphan(400)
    damage.close()
    assert [(d.offset, d.stopped) for d in found] == [(300, False), (120, False)]
    assert found[1].reason.startswith("2 messages from here on are on channels never defined")
    assert str(found[0]) == "byte 300: Chunk CRC mismatch (corrupt data) (skipped)"


def test_the_package_is_the_public_home_of_the_reader() -> None:
    import cvtstream.sources.mcap_log as package
    from cvtstream.sources.mcap_log import damage, reader, records, summary

    homes = {
        damage: ["Damage"],
        reader: ["McapLog"],
        records: ["MAGIC", "MAX_RECORD_BYTES", "LogMessage", "opcode_name"],
        summary: ["ChunkSpan", "Summary"],
    }
    assert sorted(package.__all__) == sorted(n for names in homes.values() for n in names)
    for module, names in homes.items():
        for name in names:
            assert getattr(package, name) is getattr(module, name), name

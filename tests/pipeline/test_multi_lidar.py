"""A log with several LiDAR topics, end to end on the real Ouster recording (six cloud topics)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq

from cvtstream.indexing.plan import plan_units
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import index_logs
from tests.conftest import run_cli, shared_path

SENSORS = ("os_0_128_u1", "os_0_32_u1", "os_1_128", "os_1_32_g", "os_2_128_u1", "os_2_32_u0")
TOPICS = [f"/ouster/{name}/points" for name in SENSORS]


def _ouster() -> Path:
    return shared_path("data", "real", "ouster_real_sensor_scans.mcap")


def test_each_topic_is_its_own_session_and_topic_keeps_the_plain_name() -> None:
    units = plan_units([_ouster()]).units
    assert sorted((u.topic, u.session) for u in units) == [
        (t, "ouster_real_sensor_scans@" + t.strip("/").replace("/", ".")) for t in TOPICS
    ]
    (one,) = plan_units([_ouster()], topic="/ouster/os_1_128/points").units
    assert one.session == "ouster_real_sensor_scans"


def test_index_match_and_report_on_the_real_six_topic_log(tmp_path: Path) -> None:
    # It used to put every topic in one session: (session, seq) was not unique, and the report
    # crashed with a traceback and no HTML.
    index = tmp_path / "idx"
    spec = IndexSpec(descriptor="scancontext", preset="os1-128")
    result = index_logs([_ouster()], index, spec)
    assert result.exit_code == 0 and result.rows_written == 8
    table = pq.read_table(index / "descriptors")
    keys = list(zip(table.column("session").to_pylist(), table.column("seq").to_pylist(),
                    strict=True))  # fmt: skip
    assert len(set(keys)) == len(keys) == 8
    assert len(set(table.column("session").to_pylist())) == 6
    for session, topic in zip(table.column("session").to_pylist(),
                              table.column("topic").to_pylist(), strict=True):  # fmt: skip
        assert session.endswith(topic.strip("/").replace("/", "."))
    matches = tmp_path / "m"
    done = run_cli(
        "match",
        "--index",
        str(index),
        "--query",
        "*",
        "--against",
        "all-others",
        "--out",
        str(matches),
    )
    assert done.returncode == 0, done.stderr
    report = run_cli(
        "report", "--index", str(index), "--matches", str(matches), "--out", str(tmp_path / "r")
    )
    assert report.returncode == 0, report.stderr
    html = (tmp_path / "r" / "report.html").read_text()
    assert "ouster_real_sensor_scans@ouster.os_1_128.points" in html


def test_several_topics_without_a_summary_are_refused_naming_the_fix(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap.writer import IndexType, Writer

    bare = tmp_path / "bare.mcap"  # the Ouster log again, without index or summary
    with _ouster().open("rb") as src, bare.open("wb") as dst:
        writer = Writer(
            dst, index_types=IndexType.NONE, repeat_channels=False, repeat_schemas=False,
            use_statistics=False, use_summary_offsets=False,
        )  # fmt: skip
        writer.start(profile="ros2")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(src).iter_messages(log_time_order=False):
            assert schema is not None
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding,
                                                            schema.data)  # fmt: skip
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            writer.add_message(channels[channel.id], message.log_time, message.data,
                               message.publish_time)  # fmt: skip
        writer.finish()
    result = index_logs([bare], tmp_path / "idx", IndexSpec(descriptor="scancontext"))
    assert result.exit_code == 1 and len(result.failed) == 1
    assert "point clouds on several topics" in result.failed[0]
    assert "pass --topic" in result.failed[0]

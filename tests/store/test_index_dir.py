"""The index folder: one writer at a time, one identity, a manifest, no half-written files."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pyarrow as pa
import pytest

from cvtstream.errors import ConfigError
from cvtstream.store.index_dir import IndexDir, IndexLockedError
from cvtstream.store.parquet import PartWriter, part_metadata, read_table
from cvtstream.store.schema import table_schema


def test_a_second_writer_is_refused_while_the_first_holds_the_lock(tmp_path: Path) -> None:
    locked = pytest.raises(IndexLockedError, match=r"another run is writing this index \(pid")
    with IndexDir(tmp_path / "idx"), locked:
        IndexDir(tmp_path / "idx").__enter__()
    with IndexDir(tmp_path / "idx"):  # released: the next run gets it
        pass


def test_the_store_imports_without_fcntl_and_still_refuses_a_second_writer(
    tmp_path: Path,
) -> None:
    """Windows has no fcntl: importing the store must not need it, and the lock (filelock's
    native one) still refuses a second writer with the same message."""
    script = textwrap.dedent("""
        import sys
        sys.modules["fcntl"] = None  # as on Windows: `import fcntl` raises ImportError
        import cvtstream.store
        from cvtstream.store.index_dir import IndexDir
        print("imported")
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "imported"
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys
            from cvtstream.store.index_dir import IndexDir
            with IndexDir({str(tmp_path / "idx")!r}):
                print("locked", flush=True)
                sys.stdin.read()
        """)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        with pytest.raises(IndexLockedError) as refused:
            IndexDir(tmp_path / "idx").__enter__()
        assert str(refused.value) == (
            f"{tmp_path / 'idx'}: another run is writing this index (pid {holder.pid}); wait "
            "for it or use another --out"
        )
    finally:
        holder.kill()  # SIGKILL: the OS releases its lock, nothing stale is left
        holder.wait(timeout=60)
    with IndexDir(tmp_path / "idx"):
        pass


def test_identity_is_claimed_once_and_a_different_one_refused(tmp_path: Path) -> None:
    ident = {"descriptor": {"model": "cvtnet", "weights_sha256": "ab"}, "projection": {"w": 900}}
    with IndexDir(tmp_path) as index:
        index.claim(ident)
        index.claim({"projection": {"w": 900}, "descriptor": {"weights_sha256": "ab",
                     "model": "cvtnet"}})  # fmt: skip
        other = {
            "descriptor": {"model": "cvtnet", "weights_sha256": "cd"},
            "projection": {"w": 900},
        }
        with pytest.raises(
            ConfigError, match=r'descriptor.weights_sha256: index has "ab", this run "cd"'
        ):
            index.claim(other)


def test_killed_runs_leave_only_temporaries_and_the_next_run_sweeps_them(tmp_path: Path) -> None:
    schema = table_schema("descriptors", dim=2, signature=3)
    with IndexDir(tmp_path) as index:
        part = index.part_path("s", "u1")
        writer = PartWriter(part, schema, {"unit": "u1"})
        assert writer._out.temp_path.exists() and not part.exists()  # as if killed here
        assert read_table(index.descriptors, schema).num_rows == 0  # readers skip it
    with IndexDir(tmp_path) as index:
        assert not list(index.descriptors.rglob("*.tmp"))


def test_a_part_file_appears_whole_with_its_metadata(tmp_path: Path) -> None:
    schema = table_schema("descriptors", dim=2, signature=3)
    rows = {f.name: [None] for f in schema}
    rows.update(session=["s"], log=["l"], topic=["t"], seq=[0], stamp_ns=[1], log_time_ns=[1],
                frame_id=["f"], num_points=[1])  # fmt: skip
    rows["descriptor"] = pa.FixedSizeListArray.from_arrays(pa.array([1.0, 0.0], pa.float32()), 2)
    rows["yaw_signature"] = pa.FixedSizeListArray.from_arrays(pa.array([1, 2, 3], pa.uint8()), 3)
    table = pa.Table.from_pydict(rows, schema=schema)
    with IndexDir(tmp_path) as index:
        path = index.part_path("s", "u")
        with PartWriter(path, schema, {"model": "x"}) as writer:
            writer.write(table)
            writer.write(table)
        assert part_metadata(path) == {"model": "x"}
        assert read_table(index.descriptors).num_rows == 2
        index.finish("u", {"unit": {"id": "u"}, "rows": 2, "part": str(path)})
        assert index.done("u") == {"unit": {"id": "u"}, "rows": 2, "part": str(path)}
        assert index.done("missing") is None
        with pytest.raises(ValueError), PartWriter(index.part_path("s", "v"), schema, {}):
            raise ValueError("boom")
        assert not index.part_path("s", "v").exists()

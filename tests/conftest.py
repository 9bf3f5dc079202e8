"""Shared test helpers: where the real recordings are (and a skip when they are absent), reading a
written session back, and the ROS 1 PointCloud2 definition the ROS 1 tests generate types from."""

from __future__ import annotations

import contextlib
import io
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DATA = SHARED / "data"


def pytest_configure(config: pytest.Config) -> None:
    """Under ``pytest -n N`` each worker gets its own share of the CPUs (subprocesses inherit
    it), so that N workers' torch, FAISS and OpenMP pools do not each size themselves for the
    whole machine and spin against each other."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if not worker.startswith("gw") or count < 2 or not hasattr(os, "sched_setaffinity"):
        return
    cpus = sorted(os.sched_getaffinity(0))
    # More workers than CPUs (-n 3 on 2 cores, to fill the time one waits on a process it
    # started): each still gets one CPU of its own share, round the CPUs there are.
    share = cpus[int(worker[2:]) % count :: count] or [cpus[int(worker[2:]) % len(cpus)]]
    os.sched_setaffinity(0, share)
    if "torch" in sys.modules:  # its pool was sized when it loaded
        sys.modules["torch"].set_num_threads(len(share))


@pytest.fixture(scope="session", autouse=True)
def _model_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Converted and compiled models go to a folder of the run, not the user's cache (worker
    processes inherit it)."""
    old = os.environ.get("CVTSTREAM_CACHE")
    os.environ["CVTSTREAM_CACHE"] = str(tmp_path_factory.mktemp("model-cache"))
    yield
    if old is None:
        os.environ.pop("CVTSTREAM_CACHE", None)
    else:
        os.environ["CVTSTREAM_CACHE"] = old


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or a skip saying it is missing (a user's clone has no shared/)."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is missing (it lives beside the repo)")
    return path


def read_session(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of a ROS 2 MCAP as topic -> [(log_time, decoded message)], in log order."""
    out: dict[str, list[tuple[int, Any]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, ch, m, d in reader.iter_decoded_messages():
            out.setdefault(ch.topic, []).append((m.log_time, d))
    return out


# The full text of ROS 1 sensor_msgs/PointCloud2 with its dependencies, as a bag stores it.
ROS1_POINTCLOUD2 = """\
std_msgs/Header header
uint32 height
uint32 width
sensor_msgs/PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""


def built_once(
    factory: pytest.TempPathFactory, name: str, build: Callable[[Path], None], *, copy: bool = False
) -> Path:
    """A session fixture's folder built once for the whole run, by the first xdist worker that
    asks (the others wait for it), instead of once per worker: the CVTNet indexes cost 13-20 s
    each. ``copy``: each worker gets its own copy, at the same depth so that the relative log
    paths an index stores still lead to the shared logs, for fixtures a test may write into
    (an index gets its search files and lock when first matched)."""
    from filelock import FileLock

    worker = os.environ.get("PYTEST_XDIST_WORKER")
    root = factory.getbasetemp().parent if worker else factory.getbasetemp()
    built = root / f"shared-{name}"
    with FileLock(f"{built}.lock"):
        if not (built / ".built").is_file():
            shutil.rmtree(built, ignore_errors=True)
            built.mkdir()
            build(built)
            (built / ".built").touch()
    if not copy:
        return built
    mine = root / f"{worker or 'main'}-{name}"
    if not mine.exists():
        shutil.copytree(built, mine)
    return mine


@pytest.fixture(scope="session")
def small_fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three simulated VLP-16 sessions of 30 scans (base, reverse, lane): read-only, shared."""
    from cvtstream.synth import FleetConfig, write_fleet

    return built_once(tmp_path_factory, "small_fleet", lambda out: write_fleet(
        out, FleetConfig(sessions=3, scans_per_session=30, sensor="vlp16", seed=2)))  # fmt: skip


@pytest.fixture(scope="session")
def training_fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three VLP-16 sessions of 18 scans (base, reverse, lane): about 18 m of road, so
    the tests that need far negatives take them past 8 m; three fifths of the small fleet's
    embedding work."""
    from cvtstream.synth import FleetConfig, write_fleet

    return built_once(tmp_path_factory, "training_fleet", lambda out: write_fleet(
        out, FleetConfig(sessions=3, scans_per_session=18, sensor="vlp16", seed=2)))  # fmt: skip


@pytest.fixture(scope="session")
def validation_log(tmp_path_factory: pytest.TempPathFactory, training_fleet: Path) -> Path:
    """The training fleet's 02-lane cut to its first 4 scans (every message up to the 5th
    cloud, as recorded): the validation sessions of the training tests. Validation embeds
    these and every training scan after each epoch, so 4 scans instead of 18 take a third
    off every training run."""
    from mcap.reader import make_reader as reader_of
    from mcap.writer import Writer

    def build(out: Path) -> None:
        channels: dict[int, int] = {}
        schemas: dict[int, int] = {}
        clouds = 0
        with (
            open(training_fleet / "02-lane.mcap", "rb") as f,
            open(out / "02-lane.mcap", "wb") as g,
        ):
            writer = Writer(g)
            writer.start()
            for schema, channel, message in reader_of(f).iter_messages(log_time_order=True):
                if schema is not None and schema.name.endswith("PointCloud2"):
                    clouds += 1
                    if clouds > 4:
                        break
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding,
                                                                schema.data)  # fmt: skip
                if channel.id not in channels:
                    channels[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding,
                        schemas.get(channel.schema_id, 0), channel.metadata)  # fmt: skip
                writer.add_message(channels[channel.id], message.log_time, message.data,
                                   message.publish_time, message.sequence)  # fmt: skip
            writer.finish()

    return built_once(tmp_path_factory, "validation_log", build) / "02-lane.mcap"


@pytest.fixture(scope="session")
def reference_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``make_reference_weights.py`` run into a temporary folder (released checkpoint layout)."""
    script = shared_path("reference", "make_reference_weights.py")
    shapes = shared_path("reference", "cvtnet_state_dict_shapes.json")

    def build(out: Path) -> None:
        subprocess.run([sys.executable, str(script), str(shapes), str(out / "reference.pth.tar")],
                       check=True, timeout=300)  # fmt: skip

    return built_once(tmp_path_factory, "weights", build) / "reference.pth.tar"


def trained_like(path: Path, name: str = "vlp16", **changed: object) -> Path:
    """A checkpoint as training writes one: its projection recorded (``changed``: fields of the
    preset as it was then)."""
    from cvtstream.models.checkpoints import save_checkpoint
    from cvtstream.models.cvtnet import CVTNet
    from cvtstream.projection import preset

    config = {**preset(name).model_dump(mode="json"), **changed}
    projection = {"preset": name, "config": config, "sensor": {"preset": name}}
    return save_checkpoint(CVTNet(), path, projection=projection, training={"epochs": 1})


@pytest.fixture(scope="session")
def reference_io() -> dict[str, Any]:
    """``names``, ``inputs`` [5, 10, 32, 900] and the released model's ``descriptors`` [5, 768]."""
    with np.load(shared_path("reference", "cvtnet_reference_io.npz")) as data:
        return {k: data[k] for k in data.files}


NOBODY = 65534
T = TypeVar("T")


@pytest.fixture
def world_tmp() -> Iterator[Path]:
    """A folder that the unprivileged child of :func:`unprivileged` can use (pytest's own
    temporary folders are 0700)."""
    path = Path(tempfile.mkdtemp(prefix="cvtstream-test-"))
    path.chmod(0o777)
    yield path
    for folder in path.rglob("*"):  # give back what a test locked, so it can be removed
        if folder.is_dir() and not folder.is_symlink():
            folder.chmod(0o755)
    shutil.rmtree(path, ignore_errors=True)


def unprivileged(fn: Callable[[], T]) -> T:
    """``fn()`` run as a user that folder permissions apply to.

    Root reads every folder whatever its mode, so a permission test run as root proves
    nothing: then ``fn`` runs in a forked child that has dropped to ``nobody``, and its result
    (or exception) comes back pickled. Import what ``fn`` needs first: ``nobody`` may not
    be able to read the interpreter's own files.
    """
    if os.geteuid() != 0:
        return fn()
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 0
        try:
            os.close(read)
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            try:
                payload = pickle.dumps((True, fn()))
            except BaseException as exc:
                payload = pickle.dumps((False, exc))
            with os.fdopen(write, "wb") as out:
                out.write(payload)
        except BaseException:
            code = 1
        os._exit(code)
    os.close(write)
    with os.fdopen(read, "rb") as pipe:
        data = pipe.read()
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0 and data, "child failed"
    ok, value = pickle.loads(data)
    if not ok:
        raise value
    return value  # type: ignore[no-any-return]


@pytest.fixture
def bounded() -> Iterator[None]:
    """Fuzz examples run with the address space capped (see tests/faults.py)."""
    from tests.faults import bounded_memory

    with bounded_memory():
        yield


@pytest.fixture(scope="session")
def context_index(tmp_path_factory: pytest.TempPathFactory, small_fleet: Path) -> Path:
    """The small fleet indexed with Scan Context (read-only: tests that write copy it)."""
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import index_logs

    out = tmp_path_factory.mktemp("ctx") / "idx"
    assert index_logs([small_fleet], out, IndexSpec(descriptor="scancontext")).exit_code == 0
    return out


def copy_index(index: Path, dst: Path) -> Path:
    """A writable copy of a shared index at ``dst``, without its search files or lock."""
    shutil.copytree(index, dst, ignore=shutil.ignore_patterns("search", ".lock"))
    return dst


@pytest.fixture(scope="session")
def cvtnet_index(tmp_path_factory: pytest.TempPathFactory, small_fleet: Path) -> Path:
    """The small fleet indexed with random-weight CVTNet at fp32 (read-only)."""
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.pipeline import index_logs

    spec = IndexSpec(descriptor="cvtnet", weights="random", preset="vlp16", precision="fp32",
                     batch_size=8)  # fmt: skip

    def build(out: Path) -> None:
        assert index_logs([small_fleet], out / "idx", spec).exit_code == 0

    return built_once(tmp_path_factory, "cvtnet_index", build, copy=True) / "idx"


@pytest.fixture(scope="session")
def wide_index(tmp_path_factory: pytest.TempPathFactory, context_index: Path) -> Path:
    """40 sessions cloned from the small fleet's Scan Context index, descriptors jittered: a
    fleet wide enough to kill a match run part-way and to report 1,560 pairs."""
    import pyarrow as pa

    from cvtstream.store.descriptors import read_session
    from cvtstream.store.index_dir import IndexDir
    from cvtstream.store.parquet import PartWriter, part_metadata

    out = tmp_path_factory.mktemp("wide") / "idx"
    parts = IndexDir(context_index).sessions()
    tables = [read_session(p) for p in parts.values()]
    meta = part_metadata(next(iter(parts.values()))[0])
    rng = np.random.default_rng(0)
    for i in range(40):
        t = tables[i % 3]
        flat = t.column("descriptor").combine_chunks().flatten().to_numpy()
        size = t.schema.field("descriptor").type.list_size
        noisy = pa.array((flat + rng.normal(0, 0.01, flat.shape)).astype(np.float32))
        t = t.set_column(t.schema.get_field_index("descriptor"), "descriptor",
                         pa.FixedSizeListArray.from_arrays(noisy, size))  # fmt: skip
        t = t.set_column(t.schema.get_field_index("session"), "session",
                         pa.array([f"s{i:02d}"] * len(t)))  # fmt: skip
        with PartWriter(IndexDir(out).part_path(f"s{i:02d}", "u"), t.schema, meta) as w:
            w.write(t)
    return out


def run_cli(*args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """``cvtstream ARGS`` through its console entry point, in this process: the same parsing,
    error mapping, output and exit code as the installed command, without a fresh interpreter
    importing torch for every call (the tests that need a process of their own spawn one)."""
    from cvtstream.cli import main

    argv = ["cvtstream", *map(str, args)]
    out, err = io.StringIO(), io.StringIO()
    here, saved_argv = Path.cwd(), sys.argv
    code: int | str | None = 0
    try:
        if cwd is not None:
            os.chdir(cwd)
        sys.argv = argv
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main()
            except SystemExit as exc:
                code = exc.code
    finally:
        sys.argv = saved_argv
        os.chdir(here)
    returncode = code if isinstance(code, int) else (0 if code is None else 1)
    return subprocess.CompletedProcess(argv, returncode, out.getvalue(), err.getvalue())

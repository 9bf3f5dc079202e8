"""The work of one unit: read its scans, project them, embed them in batches, return rows.

Reading and projecting run in a helper thread one batch ahead of the model (numpy, zstd and
torch release the GIL for their heavy parts, so the two overlap on two cores); the queue
between them holds two batches, so a slow model holds the reader back instead of letting it
buffer the log.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Final, Literal

import numpy as np
import pyarrow as pa
from pydantic import Field, field_validator, model_validator

from cvtstream.config import Settings
from cvtstream.errors import ConfigError, SourceError
from cvtstream.geometry import matrix_to_quat
from cvtstream.indexing.plan import Unit
from cvtstream.models.base import Descriptor, PlaceModel
from cvtstream.models.registry import RANDOM_WEIGHTS, resolve_named
from cvtstream.projection import ProjectionConfig, preset, project_batch, scan_context
from cvtstream.sources.pose_source import Auto, PoseSourceSetting
from cvtstream.sources.read_report import LogReport
from cvtstream.sources.scans import Scan, read_scans
from cvtstream.store.schema import SCHEMA_VERSION, table_schema

__all__ = ["NO_WEIGHTS", "DescriptorJob", "IndexSpec", "UnitOutput", "embed_unit"]


#: The preset of weights that record none (the released ones).
DEFAULT_PRESET: Final = "official-nclt"
NO_WEIGHTS: Final = (
    "CVTNet needs weights: train them (cvtstream train LOGS --out model.pth.tar), keep a file "
    "under a name (cvtstream weights add NAME FILE), or pass --weights random (weights: random) "
    "for an untrained baseline"
)


class IndexSpec(Settings):
    """How scans become descriptors: everything a worker needs, and nothing it does not."""

    what: ClassVar[str] = "index settings"

    descriptor: Descriptor = "cvtnet"
    weights: Literal["random"] | Path | None = Field(
        default=None, description="a checkpoint, a registered name, or random (untrained)"
    )
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    backend: Literal["auto", "torch", "openvino"] = "auto"
    preset: str = Field(
        default=DEFAULT_PRESET,
        description="default: the one the weights were trained with, else official-nclt",
    )
    force_preset: bool = Field(
        default=False, strict=True, description="project with a preset the weights contradict"
    )
    bev_head: Literal["released", "corrected"] | None = None
    threads: int | None = Field(default=None, ge=1, le=256)
    batch_size: int = Field(default=8, strict=True, ge=1, le=1024)
    poses: PoseSourceSetting = Auto()
    world_frame: str | None = None

    @model_validator(mode="before")
    @classmethod
    def _weights_and_preset(cls, data: Any) -> Any:
        """``weights: NAME`` (not a file) is a registered name: its checked file. The preset
        is the one the weights' file records they were trained with (another one asked for is
        refused, unless ``force_preset``), else the registered name's, else official-nclt: a
        network only knows the images it was trained on."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        weights, chosen, fallback = data.get("weights"), data.get("preset"), None
        if isinstance(weights, str | Path) and weights != RANDOM_WEIGHTS:
            named = resolve_named(weights)
            if named is not None:
                data["weights"], entry = named
                fallback = entry.preset
            if Path(data["weights"]).is_file():  # else refused below, by name
                from cvtstream.models.checkpoints import preset_for  # torch: only with weights

                forced = data.get("force_preset") is True
                chosen = preset_for(data["weights"], chosen, force=forced)
        chosen = chosen or fallback
        if chosen is None:
            data.pop("preset", None)
        else:
            data["preset"] = chosen
        return data

    @field_validator("weights")
    @classmethod
    def _weights_exist(cls, weights: Path | str | None) -> Path | str | None:
        if isinstance(weights, Path) and not weights.is_file():
            raise ValueError(f"weights file {weights} does not exist (and names no weights: "
                             "see cvtstream weights list)")  # fmt: skip
        return weights

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, name: str) -> str:
        if name != "auto":  # auto: chosen from the first scans before any work (index_logs)
            preset(name)  # ConfigError listing the known presets
        return name

    @property
    def checkpoint(self) -> Path | None:
        """The weights file to load; None for an untrained CVTNet (``weights: random``)."""
        return self.weights if isinstance(self.weights, Path) else None

    def check_weights(self) -> None:
        """Refuse CVTNet without weights: a random network's descriptors mean nothing, so it
        runs only when asked for (``weights: random``), never because weights were left out."""
        if self.descriptor == "cvtnet" and self.weights is None:
            raise ConfigError(NO_WEIGHTS)

    def projection(self) -> ProjectionConfig:
        return preset(self.preset)

    @classmethod
    def of_index(cls, index_dir: str | Path, backend: str = "auto") -> IndexSpec:
        """The settings an index's descriptors were made with, from its parts' metadata: to
        embed new scans (queries, turned scans, more logs) the way its rows were embedded (its
        own preset, even one forced over the weights', and random if it was made so)."""
        from cvtstream.store.index_dir import IndexDir
        from cvtstream.store.parquet import part_metadata

        part = next(iter(IndexDir(index_dir).descriptors.rglob("part-*.parquet")), None)
        if part is None:
            raise ConfigError(f"{index_dir}: no descriptors to take the model from")
        meta = part_metadata(part)
        descriptor = meta["descriptor"]
        if descriptor.get("imported"):
            raise ConfigError(
                f"{index_dir} holds descriptors of {descriptor['model']!r} imported from outside "
                "(cvtstream import): cvtstream cannot embed scans with that model; give "
                "descriptors instead, or import the new scans' descriptors"
            )
        if descriptor["model"] == "scancontext":
            return cls(descriptor="scancontext")
        weights = descriptor.get("weights")
        return cls(
            descriptor="cvtnet",
            weights=Path(weights) if weights else RANDOM_WEIGHTS,
            preset=meta["projection"]["preset"],
            force_preset=True,
            precision=descriptor.get("precision_requested", "auto"),
            bev_head=descriptor.get("bev_head"),
            backend=backend,  # type: ignore[arg-type]
        )


SIGNATURE_ROWS = 8
SIGNATURE_STEP_M = 0.05


def _quantize(heights: np.ndarray) -> np.ndarray:
    """Heights above the ground to uint8 steps of 5 cm (0 to 12.75 m)."""
    steps: np.ndarray = np.clip(np.round(heights / SIGNATURE_STEP_M), 0, 255).astype(np.uint8)
    return steps


@dataclass
class DescriptorJob:
    """A loaded model and the projection that feeds it (made once per worker), and the yaw
    signature kept beside each descriptor: a polar max-height grid, ``SIGNATURE_ROWS`` range
    bins by ``signature_columns`` azimuth bins counter-clockwise, to estimate relative yaw
    between matched scans (see :func:`cvtstream.retrieval.estimate_yaw`)."""

    spec: IndexSpec
    model: PlaceModel
    images: Callable[[list[np.ndarray]], np.ndarray]
    projection: dict[str, Any]
    signatures: Callable[[list[np.ndarray], np.ndarray], np.ndarray]
    signature_columns: int

    @property
    def schema(self) -> pa.Schema:
        return table_schema(
            "descriptors",
            dim=self.model.dim,
            signature=SIGNATURE_ROWS * self.signature_columns,
        )

    @classmethod
    def load(cls, spec: IndexSpec) -> DescriptorJob:
        if spec.descriptor == "scancontext":
            from cvtstream.models.scancontext import ScanContextModel

            settings = {"rings": 20, "sectors": 60, "max_range": 80.0, "z_offset": 2.0}

            def contexts(clouds: list[np.ndarray]) -> np.ndarray:
                return np.stack([scan_context(points, **settings) for points in clouds])  # type: ignore[arg-type]

            def polar(clouds: list[np.ndarray], _: np.ndarray) -> np.ndarray:
                grids = [scan_context(p, rings=SIGNATURE_ROWS, sectors=360) for p in clouds]
                return _quantize(np.stack(grids).reshape(len(clouds), -1))

            return cls(spec, ScanContextModel(), contexts, {"scan_context": settings}, polar, 360)
        from cvtstream.models.embedder import load_model

        spec.check_weights()
        config = spec.projection()
        model = load_model(
            spec.checkpoint, precision=spec.precision, threads=spec.threads, bev_head=spec.bev_head,
            backend=spec.backend,
        )  # fmt: skip
        if model.input_shape != config.shape:
            raise ConfigError(
                f"preset {spec.preset!r} makes {config.shape} images; the model takes "
                f"{model.input_shape}"
            )

        def riv_bev(clouds: list[np.ndarray]) -> np.ndarray:
            return project_batch(clouds, config)

        def from_bev(_: list[np.ndarray], images: np.ndarray) -> np.ndarray:
            # The bird's-eye view is a max-height grid already (rows: range, columns:
            # azimuth clockwise); pool its rows, turn its columns counter-clockwise.
            first = config.riv_channels
            bev = images[:, first] if config.include_all_layers else images[:, first:].max(1)
            rows = bev.shape[1] // SIGNATURE_ROWS * SIGNATURE_ROWS
            pooled = bev[:, :rows].reshape(len(bev), SIGNATURE_ROWS, -1, bev.shape[2]).max(2)
            return _quantize(pooled[:, :, ::-1]).reshape(len(bev), -1)

        return cls(
            spec, model, riv_bev, {"preset": spec.preset, **config.model_dump()}, from_bev,
            config.width,
        )  # fmt: skip

    def identity(self) -> dict[str, Any]:
        """What must be equal for two runs' descriptors to share a table."""
        meta = self.model.metadata
        keep = ("model", "dim", "input_shape", "weights_sha256", "random_seed", "bev_head",
                "retrieval")  # fmt: skip
        return {
            "schema": {"table": "descriptors", "version": SCHEMA_VERSION},
            "descriptor": {k: meta.get(k) for k in keep},
            "projection": self.projection,
        }

    def metadata(self) -> dict[str, Any]:
        from cvtstream import __version__

        return {
            "schema": {"table": "descriptors", "version": SCHEMA_VERSION},
            "tool_version": __version__,
            "descriptor": self.model.metadata,
            "projection": self.projection,
            "yaw_signature": {
                "rows": SIGNATURE_ROWS,
                "columns": self.signature_columns,
                "step_m": SIGNATURE_STEP_M,
                "columns_start_deg": -180.0 if self.spec.descriptor == "cvtnet" else 0.0,
            },
        }


@dataclass
class UnitOutput:
    """One unit's rows (in scan order) and what reading its log found."""

    unit: Unit
    table: pa.Table
    report: LogReport


_END = object()
_TRIM_EVERY = 8  # batches


@functools.cache
def _libc_trim() -> Callable[[], None]:
    """glibc's malloc_trim(0), or a no-op where there is none (macOS, musl)."""
    try:
        trim = ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return lambda: None

    def run() -> None:
        trim(0)

    return run


def release_memory() -> None:
    """Give freed heap back to the system. Scans, images and activations are megabytes each
    and vary in size, so glibc's heap fragments and a long run's RSS creeps up (measured:
    +330 MB over 1,200 scans); trimming every few batches keeps it flat at a cost within
    the noise. Arrow's own pool is asked to let go too."""
    pa.default_memory_pool().release_unused()
    _libc_trim()()


def _batches(scans: Iterator[Scan], size: int, images: Callable[..., np.ndarray]) -> Iterator[Any]:
    """(scans, images) batches made in a helper thread, at most two ahead."""
    out: queue.Queue[Any] = queue.Queue(maxsize=2)
    stop = threading.Event()

    def produce() -> None:
        try:
            batch: list[Scan] = []
            for scan in scans:
                if stop.is_set():
                    return
                batch.append(scan)
                if len(batch) == size:
                    out.put((batch, images([s.points for s in batch])))
                    batch = []
            if batch:
                out.put((batch, images([s.points for s in batch])))
            out.put(_END)
        except BaseException as exc:  # handed to the consumer, raised there
            out.put(exc)

    thread = threading.Thread(target=produce, name="cvtstream-reader", daemon=True)
    thread.start()
    try:
        while True:
            item = out.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a producer waiting on a full queue
            with contextlib.suppress(queue.Empty):
                out.get(timeout=0.1)


def _rows(
    unit: Unit,
    scans: list[Scan],
    descriptors: np.ndarray,
    signatures: np.ndarray,
    schema: pa.Schema,
) -> pa.Table:
    n = len(scans)
    pose = np.full((n, 7), np.nan)
    has = np.zeros(n, dtype=bool)
    for i, scan in enumerate(scans):
        if scan.pose is not None:
            q, t = matrix_to_quat(scan.pose)
            pose[i, :3], pose[i, 3:] = t, q
            has[i] = True
    columns: dict[str, Any] = {
        "session": [s.session for s in scans],
        "log": [unit.log] * n,
        "topic": [s.topic for s in scans],
        "seq": [s.seq for s in scans],
        "stamp_ns": [s.stamp_ns for s in scans],
        "log_time_ns": [s.log_time_ns for s in scans],
        "frame_id": [s.frame_id for s in scans],
        "num_points": [s.num_points for s in scans],
    }
    for k, name in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw")):
        columns[name] = pa.array(pose[:, k], mask=~has)
    dim = descriptors.shape[1]
    flat = pa.array(np.ascontiguousarray(descriptors, dtype=np.float32).reshape(-1))
    columns["descriptor"] = pa.FixedSizeListArray.from_arrays(flat, dim)
    columns["yaw_signature"] = pa.FixedSizeListArray.from_arrays(
        pa.array(np.ascontiguousarray(signatures).reshape(-1)), signatures.shape[1]
    )
    return pa.Table.from_pydict(columns, schema=schema)


def embed_unit(
    unit: Unit, job: DescriptorJob, progress: Callable[[int], None] | None = None
) -> UnitOutput:
    """Read, project and embed one unit; rows come back as one table (scan order)."""
    spec = job.spec
    reader = read_scans(
        [unit.log],
        topic=unit.topic,
        session=unit.session,
        start_ns=unit.start_ns,
        end_ns=unit.end_ns,
        poses=spec.poses,
        world_frame=spec.world_frame,
        quiet=True,  # the run lists every problem once, at its end
    )
    schema = job.schema
    tables = []
    topics: set[str] = set()
    for n, (scans, images) in enumerate(_batches(iter(reader), spec.batch_size, job.images)):
        topics.update(s.topic for s in scans)
        if unit.topic is None and len(topics) > 1:  # no summary said so when it was planned
            raise SourceError(
                Path(unit.log), f"point clouds on several topics ({', '.join(sorted(topics))}) "
                "and no summary to plan one session per topic by: pass --topic, once per topic",
            )  # fmt: skip
        signatures = job.signatures([s.points for s in scans], images)
        tables.append(_rows(unit, scans, job.model.embed(images), signatures, schema))
        del images
        if progress is not None:
            progress(len(scans))
        if n % _TRIM_EVERY == _TRIM_EVERY - 1:
            release_memory()
    table = pa.concat_tables(tables) if tables else schema.empty_table()
    logs = reader.report.logs
    report = logs[0] if logs else LogReport(unit.log, unit.session, error="log was not read")
    release_memory()
    return UnitOutput(unit, table, report)

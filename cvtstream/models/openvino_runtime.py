"""CVTNet compiled by OpenVINO: the same network, a faster CPU runtime for its attention.

The torch network is converted in two parts, :meth:`CVTNet.columns` (the column convolutions,
which see raw metres) and :meth:`CVTNet.head` (everything after them). Under bf16 the columns
are compiled in f32 and the head in bf16, as the torch path keeps its convolutions in fp32:
with the columns in bf16 too, descriptors fall below the project's cosine bound to fp32.

Converting costs seconds, so each converted pair is kept as OpenVINO IR in a cache folder,
named by what decides the graph (weights hash, input height, BEV head, cvtstream and OpenVINO
versions), and OpenVINO's own ``CACHE_DIR`` beside it keeps the compiled blobs: a second
process reads both and is ready in well under a second.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvtstream.atomic import fsync_dir, output_error
from cvtstream.errors import ModelError, OutputError
from cvtstream.models.cvtnet import CHANNELS, WIDTH, CVTNet, prepare_for_inference

__all__ = ["OpenVinoRunner", "cache_dir", "openvino_version"]

#: Environment variable naming the cache folder (default: the user's cache folder).
CACHE_ENV = "CVTSTREAM_CACHE"
INSTALL_HINT = "pip install openvino, or use backend 'torch'"


def openvino_version() -> str | None:
    """The installed OpenVINO's version, or None where it cannot be imported."""
    try:
        ov = importlib.import_module("openvino")
    except ImportError:
        return None
    return str(ov.get_version()).split("-")[0]


def cache_dir() -> Path:
    """Where converted models and compiled blobs are kept."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]) / "openvino"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "cvtstream" / "openvino"


class _Columns(torch.nn.Module):
    def __init__(self, net: CVTNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net.columns(x)


class _Head(torch.nn.Module):
    def __init__(self, net: CVTNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, ri: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        return self.net.head(ri, bev)


def _parts(net: CVTNet) -> dict[str, Any]:
    """The two parts as OpenVINO models, converted in memory."""
    import openvino as ov

    prepare_for_inference(net, torch.float32, fused=False)
    example = torch.zeros((2, CHANNELS, net.input_height, WIDTH))
    example[:, :5] = 10.0
    with torch.no_grad():
        ri, bev = net.columns(example)
    columns_shape = (-1, *ri.shape[1:])
    with warnings.catch_warnings():  # OpenVINO traces with torch.jit, which torch 2.13 deprecates
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        return {
            "columns": ov.convert_model(
                _Columns(net), example_input=example,
                input=[(-1, CHANNELS, net.input_height, WIDTH)],
            ),
            "head": ov.convert_model(
                _Head(net), example_input=(ri, bev), input=[columns_shape, columns_shape]
            ),
        }  # fmt: skip


def _convert(net: CVTNet, folder: Path) -> None:
    """Both parts as IR into ``folder``, which appears whole or not at all."""
    import openvino as ov

    parts = _parts(net)
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    try:
        for name, model in parts.items():
            ov.save_model(model, staging / f"{name}.xml", compress_to_fp16=False)
        for path in staging.iterdir():
            with path.open("rb") as f:
                os.fsync(f.fileno())
        try:
            staging.rename(folder)
        except OSError:  # another process converted it first: theirs is as good
            if not (folder / "head.xml").exists():
                raise
        fsync_dir(folder.parent)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


_CORE: Any = None
#: Compiled parts by (folder, precision, threads): compiled once per process.
_COMPILED: dict[tuple[str, str, int | None], tuple[Any, Any]] = {}


def _compile(
    models: dict[str, Any], precision: str, threads: int | None, root: Path | None
) -> tuple[Any, Any]:
    """Compile both parts (IR paths or in-memory models); ``root`` None: no blob cache."""
    global _CORE
    import openvino as ov

    if _CORE is None:
        _CORE = ov.Core()
    parts = []
    for part, hint in (("columns", "f32"), ("head", "bf16" if precision == "bf16" else "f32")):
        config: dict[str, Any] = {
            "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": hint,
            # Unpinned: several workers each pinning their threads to the first cores
            # share those cores (2 workers x 1 thread ran at half speed pinned).
            "ENABLE_CPU_PINNING": False,
        }
        if root is not None:
            # One blob folder per precision: OpenVINO 2026.4 names a blob by the model
            # alone, so an f32 and a bf16 compilation of one graph would share (and crash).
            config["CACHE_DIR"] = str(root / "compiled" / hint)
        if threads is not None:
            config["INFERENCE_NUM_THREADS"] = threads
        parts.append(_CORE.compile_model(models[part], "CPU", config))
    return parts[0], parts[1]


def _compiled(folder: Path, precision: str, threads: int | None, root: Path) -> tuple[Any, Any]:
    key = (str(folder), precision, threads)
    if key not in _COMPILED:
        models = {part: str(folder / f"{part}.xml") for part in ("columns", "head")}
        _COMPILED[key] = _compile(models, precision, threads, root)
    return _COMPILED[key]


class OpenVinoRunner:
    """Runs a converted CVTNet: ``runner(images [B, 10, H, 900]) -> [B, 768]``.

    ``key`` names what decides the graph (see the module docstring), so that the conversion
    and compilation are cached under it; None converts and compiles in memory, uncached, for
    weights that are about to change (validation during training).
    """

    def __init__(
        self,
        net: CVTNet,
        *,
        precision: str,
        key: dict[str, Any] | None,
        threads: int | None = None,
        cache: Path | None = None,
    ) -> None:
        version = openvino_version()
        if version is None:
            raise ModelError(f"backend 'openvino' needs the openvino package: {INSTALL_HINT}")
        self.version = version
        root = cache or cache_dir()
        self.folder: Path | None = None
        if key is not None:
            ident = {**key, "openvino": version, "format": 1}
            digest = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:20]
            self.folder = root / f"cvtnet-{digest}"
        try:
            if self.folder is None:
                columns, head = _compile(_parts(net), precision, threads, None)
            else:
                if not (self.folder / "head.xml").exists():
                    _convert(net, self.folder)
                columns, head = _compiled(self.folder, precision, threads, root)
        except OSError as exc:  # the cache, not OpenVINO: say where and how to move it
            where = self.folder or root
            error = output_error(where, exc)
            raise OutputError(where, f"{error.reason}; set {CACHE_ENV} to a writable "
                              "folder") from exc  # fmt: skip
        except Exception as exc:  # OpenVINO raises RuntimeError for anything it cannot do
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(
                f"OpenVINO could not compile CVTNet ({first}); use backend 'torch'"
            ) from exc
        self._columns = columns.create_infer_request()
        self._head = head.create_infer_request()

    def __call__(self, images: np.ndarray) -> np.ndarray:
        columns = self._columns.infer([images])
        out: np.ndarray = self._head.infer([columns[0], columns[1]])[0].copy()
        return out

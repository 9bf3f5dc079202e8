"""CVTNet to TorchScript or ONNX, for C++/ROS and other runtimes that do not run Python.

The exported graph is the fp32 model built from plain ops (no oneDNN-private fused ops, which
no other runtime knows), checked against the eager model on a fixed example before the file
takes its name. Files appear atomically: a failed export leaves the old file (or none).
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import get_args

import torch

from cvtstream.atomic import atomic_file
from cvtstream.choices import ExportFormat
from cvtstream.errors import InvalidArgumentError, ModelError
from cvtstream.models.cvtnet import CHANNELS, WIDTH, CVTNet, prepare_for_inference
from cvtstream.models.embedder import build_network

FORMATS: tuple[ExportFormat, ...] = get_args(ExportFormat)
#: Exported and eager descriptors must agree this well on the check example.
CHECK_ATOL = 1e-4
INPUT_NAME = "images"
OUTPUT_NAME = "descriptors"


def _example(net: CVTNet, batch: int) -> torch.Tensor:
    """A fixed, projection-like input: ranges in metres and empty (-1 / 0) pixels."""
    gen = torch.Generator().manual_seed(0)
    x = torch.rand((batch, CHANNELS, net.input_height, WIDTH), generator=gen) * 60.0
    empty = torch.rand(x.shape, generator=gen) < 0.3
    x[:, :5][empty[:, :5]] = -1.0
    x[:, 5:][empty[:, 5:]] = 0.0
    return x


def _check(path: Path, got: torch.Tensor, want: torch.Tensor) -> None:
    diff = float((got - want).abs().max())
    if not diff <= CHECK_ATOL:
        raise ModelError(f"{path}: exported model disagrees with eager by {diff:.3g}")


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The dynamo exporter logs a line per missing optional op library and warns about its
    own internals (torch's deprecations, not the user's code): keep both out of the way."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning)
            yield
    finally:
        logger.setLevel(level)


def _torchscript(net: CVTNet, example: torch.Tensor, out: Path) -> None:
    with torch.inference_mode():
        want = net(example)
    # torch 2.13 marks TorchScript deprecated; it is still what libtorch C++ loads.
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        traced = torch.jit.trace(net, example, check_trace=False)  # type: ignore[no-untyped-call]
        _check(out, traced(example), want)
        with atomic_file(out) as f:
            torch.jit.save(traced, f)


def _onnx(net: CVTNet, example: torch.Tensor, out: Path, dynamic: bool) -> None:
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise ModelError(
            "ONNX export needs onnx and onnxscript (pip install 'cvtstream[export]')"
        ) from exc
    dynamic_shapes = ({0: torch.export.Dim("batch", min=1)},) if dynamic else None
    with torch.inference_mode():
        want = net(example)
    with _quiet_exporter(), torch.no_grad():
        program = torch.onnx.export(
            net,
            (example,),
            dynamo=True,
            verbose=False,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_shapes=dynamic_shapes,
        )
    if program is None:  # pragma: no cover - dynamo=True always returns a program
        raise ModelError("torch.onnx.export returned no program")
    with tempfile.TemporaryDirectory(prefix=".export-", dir=out.parent) as tmp:
        staged = Path(tmp) / "model.onnx"
        program.save(staged, external_data=False)
        try:
            import onnxruntime as ort
        except ImportError:  # the runtime is optional: export still works without the check
            ort = None
        if ort is not None:
            session = ort.InferenceSession(str(staged), providers=["CPUExecutionProvider"])
            got = session.run(None, {INPUT_NAME: example.numpy()})[0]
            _check(out, torch.from_numpy(got), want)
        with staged.open("rb") as src, atomic_file(out) as dst:
            shutil.copyfileobj(src, dst, length=1 << 20)


def export_model(
    weights: str | Path | None,
    fmt: str,
    out: str | Path,
    *,
    batch: int | None = None,
) -> Path:
    """Write CVTNet with ``weights`` as TorchScript (``torch.jit.load``) or ONNX to ``out``.

    ``batch`` None exports a dynamic batch axis (ONNX) and traces with batch 2; an integer
    fixes the ONNX batch size. TorchScript traces stay batch-agnostic either way. Input
    ``images`` float32 [B, 10, H, 900], output ``descriptors`` float32 [B, 768].
    """
    if fmt not in FORMATS:
        raise InvalidArgumentError(f"export format must be one of {FORMATS}, not {fmt!r}")
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or batch < 1):
        raise InvalidArgumentError(f"batch must be a positive integer or None, not {batch!r}")
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    net, _ = build_network(weights)
    prepare_for_inference(net, torch.float32, fused=False)
    example = _example(net, batch or 2)
    if fmt == "torchscript":
        _torchscript(net, example, target)
    else:
        _onnx(net, example, target, dynamic=batch is None)
    return target

"""CVTNet inference: load weights, pick the precision this CPU does fast, embed numpy batches.

``precision="auto"`` (the default) runs bf16 where the CPU has AMX or AVX512-BF16 and fp32
elsewhere, as :func:`cvtstream.hardware.best_precision` decides at run time. ``"bf16"`` asked
for on a CPU without either raises :class:`ModelError` instead of running emulated bf16 (slower
than fp32, with bf16's rounding): ask for ``"auto"`` to fall back. bf16 keeps the column
convolutions, norms, softmaxes and NetVLAD's residuals in fp32 (see
:func:`cvtstream.models.cvtnet.prepare_for_inference`); on the reference inputs its
descriptors have cosine >= 0.99993 to fp32 ones.

``backend="auto"`` (the default) runs the network on OpenVINO where it is installed and the CPU
does bf16 natively (its attention is faster there), and on torch otherwise; see
:mod:`cvtstream.models.openvino_runtime`. Both give descriptors within the same bound of the
fp32 torch model, so an index does not record which one made it.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from cvtstream import choices, hardware
from cvtstream.choices import ComputePrecision as Precision
from cvtstream.choices import Runtime as Backend
from cvtstream.choices import values
from cvtstream.errors import InvalidArgumentError, ModelError
from cvtstream.models.base import check_images
from cvtstream.models.checkpoints import Checkpoint, load_weights, read_checkpoint
from cvtstream.models.cvtnet import (
    BEV_HEADS,
    CHANNELS,
    DIM,
    INPUT_HEIGHTS,
    WIDTH,
    CVTNet,
    prepare_for_inference,
)

PRECISIONS = values(choices.Precision)
BACKENDS = values(choices.Backend)
_DTYPES: dict[Precision, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16}
#: Scans per forward pass: per-scan time is flat from batch 4 up (measured here), memory is not.
MAX_BATCH = 16
RANDOM_SEED = 0


def resolve_precision(precision: str, features: hardware.CpuFeatures | None = None) -> Precision:
    """The precision to run: "auto" is what this CPU does fast; "bf16" needs AMX/AVX512-BF16."""
    if precision not in PRECISIONS:
        raise InvalidArgumentError(f"precision must be one of {PRECISIONS}, not {precision!r}")
    feats = hardware.detect() if features is None else features
    if precision == "auto":
        return hardware.best_precision(feats)
    if precision == "bf16" and not feats.native_bf16:
        raise ModelError(
            f"precision='bf16' needs a CPU with AMX or AVX512-BF16; this one "
            f"({feats.model_name or 'unknown'}) has neither, and emulated bf16 is slower than "
            f"fp32: use precision='auto' or 'fp32'"
        )
    return cast(Precision, precision)


def resolve_backend(backend: str, features: hardware.CpuFeatures | None = None) -> Backend:
    """The runtime to use: "auto" is OpenVINO where it is installed and bf16 is native."""
    from cvtstream.models.openvino_runtime import INSTALL_HINT, openvino_version

    if backend not in BACKENDS:
        raise InvalidArgumentError(f"backend must be one of {BACKENDS}, not {backend!r}")
    if backend == "torch":
        return "torch"
    installed = openvino_version() is not None
    if backend == "openvino":
        if not installed:
            raise ModelError(f"backend 'openvino' needs the openvino package: {INSTALL_HINT}")
        return "openvino"
    feats = hardware.detect() if features is None else features
    return "openvino" if installed and feats.native_bf16 else "torch"


def build_network(
    weights: str | Path | None,
    *,
    bev_head: str | None = None,
    input_height: int | None = None,
    warn_random: bool = True,
) -> tuple[CVTNet, Checkpoint | None]:
    """An fp32 CVTNet with ``weights`` loaded strictly, or seeded random weights (and a loud
    warning, unless ``warn_random`` is off: training starts from them on purpose) without.

    ``bev_head`` None takes the checkpoint's (released files: "released"); a value that
    differs from the checkpoint's is honoured with a warning.
    """
    if bev_head is not None and bev_head not in BEV_HEADS:
        raise InvalidArgumentError(f"bev_head must be one of {BEV_HEADS}, not {bev_head!r}")
    if input_height is not None and input_height not in INPUT_HEIGHTS:
        raise InvalidArgumentError(
            f"input_height must be one of {INPUT_HEIGHTS}, not {input_height!r}"
        )
    if weights is None:
        message = (
            f"cvtstream: CVTNet is RANDOMLY INITIALISED (seed {RANDOM_SEED}), an untrained "
            "baseline whose descriptors mean nothing for place recognition; for a trained model "
            "pass weights=... (--weights on the command line)"
        )
        if warn_random:
            warnings.warn(message, UserWarning, stacklevel=3)
        head = bev_head or "released"
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(RANDOM_SEED)
            net = CVTNet(input_height=input_height or 32, bev_head=head)
        return net, None
    ckpt = read_checkpoint(weights)
    if input_height is not None and input_height != ckpt.input_height:
        raise InvalidArgumentError(
            f"input_height={input_height} asked for, but {ckpt.path} holds a model for "
            f"{ckpt.input_height}-row images"
        )
    head = bev_head or ckpt.bev_head
    if head != ckpt.bev_head:
        untrained = " (never trained in released weights)" if head == "corrected" else ""
        warnings.warn(
            f"{ckpt.path}: was saved with bev_head={ckpt.bev_head!r}; running it with "
            f"bev_head={head!r}, so the BEV block comes from "
            f"{'net_vlad_bev' if head == 'corrected' else 'net_vlad_ri'}{untrained}",
            UserWarning,
            stacklevel=3,
        )
    net = CVTNet(input_height=ckpt.input_height, bev_head=head)
    return load_weights(net, ckpt), ckpt


class CVTNetModel:
    """A CVTNet ready to embed: ``embed(float32 [B, 10, H, 900]) -> float32 [B, 768]``."""

    name = "cvtnet"
    dim = DIM

    def __init__(
        self,
        network: CVTNet,
        *,
        precision: Precision,
        checkpoint: Checkpoint | None,
        requested: str = "auto",
        backend: Backend = "torch",
        threads: int | None = None,
        cached: bool = True,
    ) -> None:
        """``cached`` False keeps OpenVINO's conversion out of the cache, for weights that are
        about to change (validation while training); ``network`` is prepared in place."""
        self._backend: Backend = backend
        self._runtime: Any = None
        if backend == "openvino":
            from cvtstream.models.openvino_runtime import OpenVinoRunner

            key = {
                "weights_sha256": None if checkpoint is None else checkpoint.sha256,
                "random_seed": RANDOM_SEED if checkpoint is None else None,
                "bev_head": network.bev_head,
                "input_height": network.input_height,
            }
            self._runtime = OpenVinoRunner(
                network, precision=precision, key=key if cached else None, threads=threads
            )
        self._net = prepare_for_inference(network, _DTYPES[precision])
        self._precision: Precision = precision
        self._checkpoint = checkpoint
        self._requested = requested
        self.max_batch = MAX_BATCH

    @property
    def network(self) -> CVTNet:
        """The torch module (in eval mode, weights possibly bf16)."""
        return self._net

    @property
    def backend(self) -> Backend:
        """The runtime that computes the descriptors ("torch" or "openvino")."""
        return self._backend

    @property
    def precision(self) -> Precision:
        """The precision actually used ("bf16" or "fp32")."""
        return self._precision

    @property
    def input_shape(self) -> tuple[int, int, int]:
        return (CHANNELS, self._net.input_height, WIDTH)

    @property
    def random_init(self) -> bool:
        return self._checkpoint is None

    @property
    def metadata(self) -> dict[str, Any]:
        ckpt = self._checkpoint
        from cvtstream import __version__

        return {
            "model": self.name,
            "dim": self.dim,
            "input_shape": list(self.input_shape),
            "weights": None if ckpt is None else str(ckpt.path.resolve()),
            "weights_sha256": None if ckpt is None else ckpt.sha256,
            "epoch": None if ckpt is None else ckpt.epoch,
            "random_init": ckpt is None,
            "random_seed": RANDOM_SEED if ckpt is None else None,
            "bev_head": self._net.bev_head,
            "input_height": self._net.input_height,
            "precision": self._precision,
            "precision_requested": self._requested,
            "threads": torch.get_num_threads(),
            "backend": self._backend,
            "backend_version": (
                torch.__version__ if self._runtime is None else self._runtime.version
            ),
            "torch_version": torch.__version__,
            "cvtstream_version": __version__,
            "cpu_features": hardware.detect().as_dict(),
        }

    def embed(self, images: np.ndarray) -> np.ndarray:
        """float32 [B, 10, H, 900] projections -> float32 [B, 768] descriptors.

        Each 256-block (RIV, fused, BEV) has unit norm. Large batches run ``max_batch`` scans
        at a time.
        """
        arr = check_images(images, self.input_shape, "CVTNet")
        out = np.empty((arr.shape[0], self.dim), dtype=np.float32)
        with torch.inference_mode():
            for start in range(0, arr.shape[0], self.max_batch):
                chunk = arr[start : start + self.max_batch]
                out[start : start + chunk.shape[0]] = self._forward(chunk)
        return out

    def _forward(self, chunk: np.ndarray) -> np.ndarray:
        if self._runtime is not None:
            got: np.ndarray = self._runtime(chunk)
            return got
        out: np.ndarray = self._net(torch.from_numpy(chunk)).float().numpy()
        return out


def load_model(
    weights: str | Path | None = None,
    *,
    precision: str = "auto",
    threads: int | None = None,
    bev_head: str | None = None,
    input_height: int | None = None,
    backend: str = "auto",
) -> CVTNetModel:
    """Load CVTNet for inference.

    ``weights``: a ``*.pth.tar`` (released layout, bare or DataParallel state_dicts too);
    None builds a seeded random model and warns loudly (descriptors are meaningless).
    ``precision``: "auto" | "fp32" | "bf16" (see the module docstring). ``threads`` calls
    ``torch.set_num_threads``, which is per process: it changes every torch op in it.
    ``bev_head``: None = as recorded in the file ("released" for the authors' files).
    ``input_height`` (32 or 64) only matters without weights. ``backend``: "auto" | "torch"
    | "openvino" (see the module docstring).
    """
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise InvalidArgumentError(f"threads must be a positive integer, not {threads!r}")
        torch.set_num_threads(threads)
    used = resolve_precision(precision)
    runtime = resolve_backend(backend)
    network, checkpoint = build_network(weights, bev_head=bev_head, input_height=input_height)
    return CVTNetModel(network, precision=used, checkpoint=checkpoint, requested=precision,
                       backend=runtime, threads=threads)  # fmt: skip

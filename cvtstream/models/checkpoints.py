"""CVTNet weights files: the release's ``*.pth.tar`` layout, read safely, written atomically.

A released checkpoint is ``torch.save({'epoch', 'state_dict', 'optimizer'})``; the deterministic
reference weights leave out 'optimizer', DataParallel saves prefix every key with ``module.``
and some users keep a bare state_dict. All four load. Files are read with
``weights_only=True``: tensors and plain containers only, never pickled code, so a file that
needs more is refused rather than executed.

Files written here add a ``'cvtstream'`` block (``bev_head``, ``input_height``, ``version``) so a
model trained with the corrected BEV head comes back with it; released files have no such block
and load as ``bev_head="released"``. Files written by training also record, in that block, the
``projection`` they were trained with (preset, its full config, the sensor measured on the
training scans) and how (``training``: sessions, epochs, validation Recall@1), so ``index``
projects as the network learnt and refuses a preset that contradicts it
(:func:`preset_for`).
"""

from __future__ import annotations

import hashlib
import io
import pickle
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor, nn

from cvtstream.atomic import atomic_file
from cvtstream.choices import BevHead
from cvtstream.errors import CheckpointError, ConfigError, ModelError
from cvtstream.models.cvtnet import BEV_HEADS, INPUT_HEIGHTS, CVTNet

#: The block this package adds to the files it writes; bump ``FORMAT`` on incompatible change.
META_KEY = "cvtstream"
FORMAT = 1
_SHOW = 5  # keys named per kind of mismatch


@dataclass(frozen=True)
class Checkpoint:
    """What a weights file holds, already checked for shape (not yet for fit to a model)."""

    path: Path
    state_dict: dict[str, Tensor]
    sha256: str
    bev_head: BevHead
    input_height: int
    epoch: int | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def released_format(self) -> bool:
        """True for files without this package's block (the authors' own, or hand-made)."""
        return not self.meta

    @property
    def projection(self) -> dict[str, Any] | None:
        """The projection training recorded (``preset``, ``config``, ``sensor``); None for
        released files and those written before checkpoints recorded it."""
        block = self.meta.get("projection")
        return dict(block) if isinstance(block, Mapping) and block.get("preset") else None


def _listing(keys: list[str]) -> str:
    shown = ", ".join(keys[:_SHOW])
    return shown + (f", ... (+{len(keys) - _SHOW} more)" if len(keys) > _SHOW else "")


def _torch_load(data: bytes, path: Path) -> Any:
    try:
        with warnings.catch_warnings():  # "protocol N was not the default": noise for users
            warnings.filterwarnings("ignore", message=r"Detected pickle protocol")
            return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights_only" in str(exc) or "Weights only load failed" in str(exc):
            raise CheckpointError(
                path,
                "refused: the file holds more than tensors and plain containers (pickled code "
                "or objects), and cvtstream only loads weights with weights_only=True; re-save "
                "its state_dict with torch.save to use it",
            ) from exc
        raise CheckpointError(path, f"not a torch checkpoint ({_one_line(exc)})") from exc
    except Exception as exc:  # torch raises RuntimeError, EOFError, ValueError... for bad files
        raise CheckpointError(
            path, f"not a readable torch checkpoint (truncated or another format): {_one_line(exc)}"
        ) from exc


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__  # torch's own messages wrap


def _extract_state_dict(obj: Any, path: Path) -> dict[str, Tensor]:
    if isinstance(obj, Mapping) and "state_dict" in obj:
        raw = obj["state_dict"]
    elif isinstance(obj, Mapping) and obj and all(isinstance(v, Tensor) for v in obj.values()):
        raw = obj  # a bare state_dict
    else:
        found = sorted(map(str, obj.keys()))[:_SHOW] if isinstance(obj, Mapping) else []
        what = f"a dict with keys {found}" if found else type(obj).__name__
        raise CheckpointError(path, f"no 'state_dict' in the file (it holds {what})")
    if not isinstance(raw, Mapping):
        raise CheckpointError(path, f"'state_dict' is a {type(raw).__name__}, not a mapping")
    bad = [str(k) for k, v in raw.items() if not isinstance(k, str) or not isinstance(v, Tensor)]
    if bad:
        raise CheckpointError(path, f"'state_dict' has non-tensor entries: {_listing(bad)}")
    state = cast(dict[str, Tensor], dict(raw))
    if state and all(k.startswith("module.") for k in state):  # saved from nn.DataParallel
        state = {k[len("module.") :]: v for k, v in state.items()}
    return state


def _meta(obj: Any, path: Path) -> dict[str, Any]:
    meta = obj.get(META_KEY) if isinstance(obj, Mapping) else None
    if meta is None:
        return {}
    if not isinstance(meta, Mapping):
        raise CheckpointError(path, f"'{META_KEY}' block is a {type(meta).__name__}, not a dict")
    return dict(meta)


def read_checkpoint(path: str | Path) -> Checkpoint:
    """Read and check a weights file: released layout, reference weights, bare or DataParallel."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError as exc:
        raise CheckpointError(p, "no such file") from exc
    except IsADirectoryError as exc:
        raise CheckpointError(p, "is a directory, not a weights file") from exc
    except OSError as exc:
        raise CheckpointError(p, f"cannot read: {exc.strerror or exc}") from exc
    obj = _torch_load(data, p)
    state = _extract_state_dict(obj, p)
    meta = _meta(obj, p)
    bev_head = meta.get("bev_head", "released")
    if bev_head not in BEV_HEADS:
        raise CheckpointError(p, f"unknown bev_head {bev_head!r} (expected one of {BEV_HEADS})")
    inferred = 64 if "featureExtracter_RI.conv0.weight" in state else 32
    height = meta.get("input_height", inferred)
    if height not in INPUT_HEIGHTS or height != inferred:
        raise CheckpointError(
            p, f"input_height {height!r} does not match its weights (they are for {inferred})"
        )
    epoch = obj.get("epoch") if isinstance(obj, Mapping) else None
    return Checkpoint(
        path=p,
        state_dict=state,
        sha256=hashlib.sha256(data).hexdigest(),
        bev_head=cast(BevHead, bev_head),
        input_height=int(height),
        epoch=epoch if isinstance(epoch, int) else None,
        meta=meta,
    )


def mismatch_report(model: nn.Module, state: Mapping[str, Tensor]) -> str | None:
    """None when ``state`` fits ``model`` exactly (keys and shapes), else what differs."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k} (file {list(state[k].shape)}, model {list(v.shape)})"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing keys: {_listing(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected keys: {_listing(unexpected)}")
    if shapes:
        parts.append(f"{len(shapes)} shape mismatches: {_listing(shapes)}")
    return "; ".join(parts) if parts else None


def load_weights(model: CVTNet, checkpoint: Checkpoint) -> CVTNet:
    """``load_state_dict(strict=True)``, with a CheckpointError naming what does not fit."""
    problem = mismatch_report(model, checkpoint.state_dict)
    if problem:
        raise CheckpointError(
            checkpoint.path,
            f"does not fit CVTNet (input_height {model.input_height}, "
            f"{len(model.state_dict())} keys): {problem}",
        )
    try:
        model.load_state_dict(checkpoint.state_dict, strict=True)
    except RuntimeError as exc:  # e.g. a dtype that cannot be copied into fp32
        raise CheckpointError(checkpoint.path, f"cannot load its state_dict: {exc}") from exc
    return model


def save_checkpoint(
    model: CVTNet,
    path: str | Path,
    *,
    epoch: int = 0,
    optimizer: torch.optim.Optimizer | Mapping[str, Any] | None = None,
    training: Mapping[str, Any] | None = None,
    projection: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``model`` in the release's layout plus the ``'cvtstream'`` block, atomically
    (with ``training``, how it was trained: the sessions, the schedule, why it stopped; with
    ``projection``, the images it was trained on: ``preset``, ``config``, ``sensor``).

    The state_dict is saved fp32 and contiguous. A model whose weights were cast to bf16 for
    inference is refused: saving it would keep the rounding.
    """
    from cvtstream import __version__

    low = [
        k
        for k, v in model.state_dict().items()
        if v.is_floating_point() and v.dtype != torch.float32
    ]
    if low:
        raise ModelError(
            f"refusing to save reduced-precision weights ({_listing(low)}): save the fp32 model"
        )
    state = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    if isinstance(optimizer, torch.optim.Optimizer):
        opt_state: Mapping[str, Any] | None = optimizer.state_dict()
    else:
        opt_state = optimizer
    payload = {
        "epoch": int(epoch),
        "state_dict": state,
        "optimizer": opt_state,
        META_KEY: {
            "bev_head": model.bev_head,
            "input_height": model.input_height,
            "version": __version__,
            "format": FORMAT,
            **({"training": dict(training)} if training is not None else {}),
            **({"projection": dict(projection)} if projection is not None else {}),
        },
    }
    out = Path(path)
    with atomic_file(out) as f:
        torch.save(payload, f)
    return out


def preset_for(path: str | Path, asked: str | None, *, force: bool = False) -> str | None:
    """The projection preset to embed with the weights at ``path``: the one they were trained
    with, when the file records it (``asked`` None or "auto" takes it). A different ``asked``
    is refused, as is a recorded preset whose config has changed since, unless ``force``:
    images projected otherwise are not the ones the network learnt. None when the file
    records none (released files): then ``asked`` or the caller's default applies."""
    from cvtstream.projection.presets import preset

    recorded = read_checkpoint(path).projection
    if recorded is None:
        return asked
    name = str(recorded["preset"])
    how = "pass --force-preset (force_preset: true) to project with"
    if asked not in (None, "auto", name):
        if force:
            return asked
        raise ConfigError(
            f"{path}: these weights were trained with preset {name!r}, not the {asked!r} asked "
            f"for, so {asked!r} images are not what they learnt; leave the preset out, or {how} "
            f"{asked!r} anyway"
        )
    now = preset(name).model_dump(mode="json")
    then = recorded.get("config") or now
    changed = sorted(k for k in now.keys() | then.keys() if now.get(k) != then.get(k))
    if changed and not force:
        raise ConfigError(
            f"{path}: preset {name!r} has changed since these weights were trained with it "
            f"({', '.join(changed)} differ); {how} today's {name!r} anyway"
        )
    return name

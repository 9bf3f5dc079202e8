"""Training CVTNet: the paper's loss and schedule, released-format checkpoints, resumable.

One step is one tuple, as released: the query, its positives and its negatives, 13 images.
Loss (margin 0.5 on squared distances): the hardest positive against each negative, hinges
summed, back-propagated through the images it reaches only (:mod:`.step`). Adam (lr 5e-6), the
learning rate times 0.9 every 5 epochs. Recall@1 on the validation sessions (against the
training scans), measured on the starting weights as epoch 0 and after every epoch, decides
which checkpoint is the best (and, with ``patience``, when to stop): an epoch is kept only if
it beats the start, so training never hands back a network worse on validation than the one
it began with. ``OUT`` holds the best, ``OUT.last`` the latest with its optimiser, from which a
run resumes; both record the schedule, the sessions and the projection (with the sensor
measured on the training scans) that ``index`` then embeds with. Negatives are random as
released, or with ``mining="hard"`` half the hardest by the descriptors of each epoch's start
(the validation's own embedding of the training scans, when there is one). With ``augment``
every image of a tuple is projected anew from its points, changed as another drive might have
seen them (:mod:`.augment`). bf16 autocast where the CPU does bf16 natively; a CUDA GPU when
there is one. Validation embeds with a CPU copy of the network as ``index`` does (bf16 weights
where native, torch or OpenVINO by ``backend``): 2.7x faster than the fp32 eager pass it
replaced.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvtstream.errors import ConfigError
from cvtstream.models.checkpoints import read_checkpoint, save_checkpoint
from cvtstream.models.cvtnet import CVTNet
from cvtstream.models.embedder import (
    CVTNetModel,
    build_network,
    resolve_backend,
    resolve_precision,
)
from cvtstream.projection.presets import guess_log_preset, preset
from cvtstream.projection.riv_bev import project_batch
from cvtstream.training.augment import augment_points
from cvtstream.training.config import TrainConfig
from cvtstream.training.data import ScanCache, build_cache
from cvtstream.training.step import tuple_step
from cvtstream.training.tuples import TupleSampler

__all__ = ["TrainConfig", "TrainResult", "check_inputs", "train"]


@dataclass
class TrainResult:
    """The validation history; ``stopped_early`` when ``patience`` ended the run, the
    training sessions none of whose scans had a positive (they gave only negatives), and the
    device the steps ran on."""

    best_recall: float | None
    best_epoch: int | None
    epochs_run: int
    history: list[dict[str, Any]] = field(default_factory=list)
    stopped_early: bool = False
    without_positives: list[str] = field(default_factory=list)
    device: str = "cpu"
    out: Path | None = None

    def summary(self) -> dict[str, Any]:
        """What ``train --json`` ends with."""
        return {"out": self.out, "last": f"{self.out}.last", "best_epoch": self.best_epoch,
                "best_recall_at_1": self.best_recall, "epochs_run": self.epochs_run,
                "stopped_early": self.stopped_early,
                "without_positives": self.without_positives, "device": self.device}  # fmt: skip


def _embed(net: CVTNet, caches: list[ScanCache], config: TrainConfig) -> list[np.ndarray]:
    """Every scan of each cache embedded by one CPU copy of ``net``, as ``index`` would (one
    copy, so OpenVINO converts the weights once)."""
    model = CVTNetModel(
        copy.deepcopy(net).cpu(), precision=resolve_precision(config.precision),
        checkpoint=None, backend=resolve_backend(config.backend), cached=False,
    )  # fmt: skip
    step = model.max_batch
    return [
        np.concatenate(
            [model.embed(c.batch(range(s, min(s + step, len(c))))) for s in range(0, len(c), step)]
        )
        for c in caches
    ]


def _validate(
    net: CVTNet, db: ScanCache, queries: ScanCache, radius: float, config: TrainConfig
) -> tuple[float | None, np.ndarray]:
    """Recall@1 of the validation scans against the training scans (queries with a true
    match within ``radius`` only; None when none has one), and the training scans'
    descriptors, which hard mining reuses: the next epoch starts from these weights."""
    a, b = _embed(net, [db, queries], config)
    d2 = (b**2).sum(1)[:, None] - 2 * b @ a.T + (a**2).sum(1)[None]
    top1 = np.argmin(d2, axis=1)
    geo = np.linalg.norm(queries.position[:, None] - db.position[None], axis=2)
    has = (geo <= radius).any(axis=1)
    if not has.any():
        return None, a
    return float((geo[np.arange(len(top1)), top1] <= radius)[has].mean()), a


def _resumable_settings(config: TrainConfig) -> dict[str, Any]:
    """What must not change between a run and its resumption: everything but the epochs, when
    to stop and the validation runtime (whose descriptors agree within the precision bound)."""
    settings = config.model_dump(mode="json", exclude={"epochs", "out", "backend", "patience"})
    for key in ("sessions", "val"):
        settings[key] = [str(Path(p).resolve()) for p in settings[key]]
    if settings["weights"] is not None:
        settings["weights"] = str(Path(settings["weights"]).resolve())
    return settings


def _check_same_settings(last: Path, before: dict[str, Any], now: dict[str, Any]) -> None:
    changed = sorted(k for k in before.keys() | now.keys() if before.get(k) != now.get(k))
    if changed:
        what = "; ".join(f"{k}: {before.get(k)!r} then, {now.get(k)!r} now" for k in changed)
        raise ConfigError(
            f"{last}: cannot resume, it was trained with other settings ({what}); use the "
            "same settings, or another --out to start afresh"
        )


def check_inputs(config: TrainConfig) -> None:
    """Refuse sessions that are not there, and a precision or runtime this machine lacks,
    before minutes of caching, not after. (Not a validator: a pipeline's train stage may name
    logs its synth stage has yet to write.)"""
    missing = [str(p) for p in [*config.sessions, *config.val] if not Path(p).exists()]
    if missing:
        raise ConfigError(f"training sessions that do not exist: {', '.join(missing)}")
    resolve_precision(config.precision)
    if config.val:
        resolve_backend(config.backend)


def train(
    config: TrainConfig,
    *,
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train (or resume training) per ``config``; returns the validation history."""
    check_inputs(config)
    torch.manual_seed(config.seed)
    projection = preset(config.preset)
    recorded = {"preset": config.preset, "config": projection.model_dump(mode="json"),
                "sensor": _sensor(config)}  # fmt: skip
    out = config.out
    out.parent.mkdir(parents=True, exist_ok=True)
    last = out.with_name(out.name + ".last")
    start_epoch = 0
    stopped = False  # a run that patience ended stays ended while patience is asked for
    opt_state: dict[str, Any] | None = None
    best: list[Any] = [None, None]  # recall, epoch
    settings = _resumable_settings(config)
    if last.exists():
        ckpt = read_checkpoint(last)
        net, _ = build_network(last)
        start_epoch = ckpt.epoch or 0
        stopped = bool(ckpt.meta.get("training", {}).get("stopped_early"))
        opt_state = torch.load(last, map_location="cpu", weights_only=True).get("optimizer")
        if opt_state:
            best = list(opt_state.pop("cvtstream_best", best))
            _check_same_settings(last, opt_state.pop("cvtstream_settings", settings), settings)
    else:
        net, _ = build_network(config.weights, bev_head=config.bev_head, warn_random=False)
    cache = build_cache(config.sessions, out.with_name(out.name + ".train-cache"), projection,
                        points=config.augment is not None)  # fmt: skip
    val = (
        build_cache(config.val, out.with_name(out.name + ".val-cache"), projection)
        if config.val
        else None
    )
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    net.to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    if opt_state:
        optimizer.load_state_dict(opt_state)
    sampler = TupleSampler(
        cache, config.positives, config.negatives, config.positive_m, config.negative_m,
        config.labels, config.seed,
    )  # fmt: skip
    anchors = sampler.anchors(config.anchors_every)
    barren = _without_positives(cache, anchors)
    if not anchors:
        raise ConfigError(
            f"no scan has another within {config.positive_m} m: the sessions give no positives "
            f"({', '.join(barren)})"
        )
    bf16 = device.type == "cpu" and resolve_precision(config.precision) == "bf16"
    result = TrainResult(best_recall=best[0], best_epoch=best[1], epochs_run=0,
                         without_positives=barren, device=device.type, out=out,
                         stopped_early=stopped and config.patience is not None)  # fmt: skip
    rng = np.random.default_rng(config.seed + start_epoch)
    descriptors = None  # the training scans' under the current weights, once validation has them
    if val is not None and start_epoch == 0:  # the start is the bar every epoch must clear
        clock = time.perf_counter()
        recall, descriptors = _validate(net, cache, val, config.val_radius_m, config)
        record = {"epoch": 0, "loss": None, "recall_at_1": recall, "lr": None,
                  "seconds": time.perf_counter() - clock, "mining_seconds": 0.0,
                  "active_negatives": None}  # fmt: skip
        if recall is not None:
            result.best_recall, result.best_epoch = recall, 0
            _save(net, out, device, epoch=0, training=_schedule(config, result, recall),
                  projection=recorded)  # fmt: skip
        result.history.append(record)
        if on_epoch is not None:
            on_epoch(record)
    for epoch in range(start_epoch, config.epochs if not result.stopped_early else 0):
        for group in optimizer.param_groups:  # StepLR, computed: exact on resume too
            group["lr"] = config.lr * config.lr_gamma ** (epoch // config.lr_step_epochs)
        clock = time.perf_counter()
        if config.mining == "hard":  # descriptors of this epoch's start, for its negatives
            sampler.refresh(descriptors if descriptors is not None
                            else _embed(net, [cache], config)[0])  # fmt: skip
        mined = time.perf_counter() - clock
        net.train()
        order = rng.permutation(anchors)[: config.max_steps]
        losses, active = [], []
        for step, anchor in enumerate(order.tolist()):
            q, pos, neg = sampler.tuple(anchor)
            rows = [q, *pos, *neg]
            if config.augment is None:
                batch = cache.batch(rows)
            else:
                clouds = [augment_points(cache.points(r), config.augment, rng,
                                         projection.bev_height_offset) for r in rows]  # fmt: skip
                batch = project_batch(clouds, projection)
            images = torch.from_numpy(batch).to(device)
            done = tuple_step(net, optimizer, images, len(pos), config.margin, bf16=bf16)
            losses.append(done.loss)
            active.append(done.active_negatives)
            if on_step is not None:
                on_step(step + 1, len(order), float(np.mean(losses)))
        recall, descriptors = (
            _validate(net, cache, val, config.val_radius_m, config)
            if val is not None
            else (None, None)
        )
        record = {
            "epoch": epoch + 1,
            "loss": float(np.mean(losses)) if losses else math.nan,
            "recall_at_1": recall,
            "lr": optimizer.param_groups[0]["lr"],
            "seconds": time.perf_counter() - clock,
            "mining_seconds": mined,
            "active_negatives": float(np.mean(active)) if active else math.nan,
        }
        # Without a validation Recall@1 (no sessions, or no query near a training scan) the
        # latest is the best, as it is without validation.
        improved = recall is None or result.best_recall is None or recall > result.best_recall
        stale = epoch + 1 - (result.best_epoch or 0) if not improved else 0
        stop = config.patience is not None and stale >= config.patience
        if improved:
            result.best_recall, result.best_epoch = recall, epoch + 1
            _save(net, out, device, epoch=epoch + 1, training=_schedule(config, result, recall),
                  projection=recorded)  # fmt: skip
        state = optimizer.state_dict()
        state["cvtstream_best"] = [result.best_recall, result.best_epoch]
        state["cvtstream_settings"] = settings
        schedule = _schedule(config, result, recall, stop)
        _save(net, last, device, epoch=epoch + 1, optimizer=state, training=schedule,
              projection=recorded)  # fmt: skip
        result.history.append(record)
        result.epochs_run += 1
        if on_epoch is not None:
            on_epoch(record)
        if stop:
            result.stopped_early = True
            break
    return result


def _save(net: CVTNet, path: Path, device: torch.device, **fields: Any) -> None:
    """A checkpoint written from the CPU (a GPU-trained one loads anywhere); training goes on
    on ``device``."""
    save_checkpoint(net.cpu(), path, **fields)
    net.to(device)


def _schedule(
    config: TrainConfig, result: TrainResult, recall: float | None, stopped: bool = False
) -> dict[str, Any]:
    """What a checkpoint records of how it was trained: on which sessions, how long, its own
    validation Recall@1 (``recall``) and the best one, so a file says where it comes from."""
    return {
        "sessions": [str(Path(p).resolve()) for p in config.sessions],
        "val": [str(Path(p).resolve()) for p in config.val], "epochs": config.epochs,
        "recall_at_1": recall, "lr": config.lr, "lr_step_epochs": config.lr_step_epochs,
        "lr_gamma": config.lr_gamma, "patience": config.patience,
        "best_epoch": result.best_epoch, "best_recall_at_1": result.best_recall,
        "stopped_early": stopped,
    }  # fmt: skip


def _sensor(config: TrainConfig) -> dict[str, Any]:
    """The sensor of the training scans, as measured: the preset whose vertical field of view
    fits the first scans of the first session (``preset`` None, and why, when none does)."""
    try:
        guess = guess_log_preset(config.sessions[0])
    except ConfigError as exc:
        return {"preset": None, "note": str(exc)}
    return {"preset": guess.name, "fov_up_deg": round(guess.fov_up_deg, 2),
            "fov_down_deg": round(guess.fov_down_deg, 2), "scans": guess.scans,
            "log": str(Path(config.sessions[0]).resolve())}  # fmt: skip


def _without_positives(cache: ScanCache, anchors: list[int]) -> list[str]:
    """Training sessions none of whose scans is an anchor (no scan within positive_m)."""
    having = set(cache.session[anchors].tolist()) if anchors else set()
    return sorted(set(cache.session.tolist()) - having)

"""Commands for the model itself: ``train``, ``weights`` and ``export``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from cvtstream.choices import BevHead, ExportFormat, Labels, Mining, Precision, Runtime
from cvtstream.cli.choices import OFFICIAL_NCLT, Preset
from cvtstream.cli.output import JsonFlag, console, count, emit, err_console
from cvtstream.errors import InvalidArgumentError


def print_epoch(record: dict[str, Any]) -> None:
    recall = record["recall_at_1"]
    shown = "-" if recall is None else f"{100 * recall:.1f} %"
    if record["epoch"] == 0:  # validation of the starting weights, before any step
        console.print(f"start: Recall@1 {shown}, {record['seconds']:.0f} s")
        return
    console.print(
        f"epoch {record['epoch']}: loss {record['loss']:.4f}, Recall@1 {shown}, "
        f"lr {record['lr']:.2e}, {record['seconds']:.0f} s"
    )


def train(
    logs: Annotated[
        list[Path] | None, typer.Argument(help="Training logs (files or folders).")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Checkpoint (*.pth.tar).")] = None,
    sessions: Annotated[
        list[Path] | None, typer.Option("--sessions", help="Training logs (older spelling).")
    ] = None,
    val: Annotated[
        list[Path] | None, typer.Option(help="Validation logs (Recall@1 picks the best).")
    ] = None,
    epochs: Annotated[int, typer.Option(help="Epochs (a run resumes from OUT.last).")] = 10,
    preset: Annotated[Preset, typer.Option(help="Projection preset.")] = OFFICIAL_NCLT,
    weights: Annotated[
        str | None, typer.Option(help="Start from these weights: a file, or a name.")
    ] = None,
    labels: Annotated[Labels, typer.Option(help="Positives by distance or overlap.")] = "distance",
    mining: Annotated[
        Mining, typer.Option(help="Negatives: random, or half the hardest (each epoch).")
    ] = "random",
    augment: Annotated[
        bool,
        typer.Option(help="Range noise, dropout, mount height/pitch, occlusion, per image."),
    ] = False,
    anchors_every: Annotated[int, typer.Option(help="Every N-th scan is an anchor.")] = 5,
    max_steps: Annotated[int | None, typer.Option(help="Tuples per epoch at most.")] = None,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 5e-6,
    precision: Annotated[Precision, typer.Option(help="bf16: autocast.")] = "auto",
    bev_head: Annotated[BevHead, typer.Option(help="BEV branch's NetVLAD.")] = "released",
    backend: Annotated[
        Runtime, typer.Option(help="Runtime of the validation embedding.")
    ] = "torch",
    patience: Annotated[
        int | None, typer.Option(help="Stop after N epochs without a better --val Recall@1.")
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Train CVTNet on your logs: labels from their poses, the paper's loss, released format."""
    from rich.progress import Progress

    from cvtstream.pipeline.train import TrainEvents, run_train
    from cvtstream.training.config import TrainConfig
    from cvtstream.training.trainer import check_inputs

    if out is None:
        raise InvalidArgumentError("train needs --out, the checkpoint to write")
    training = [*(logs or []), *(sessions or [])]
    if not training:
        raise InvalidArgumentError("train needs training logs: cvtstream train LOGS... --out M")
    config = TrainConfig.model_validate({
        "sessions": training, "out": out, "val": val or [], "epochs": epochs,
        "preset": preset.value, "weights": weights, "labels": labels,
        "anchors_every": anchors_every, "max_steps": max_steps, "lr": lr,
        "precision": precision, "bev_head": bev_head, "backend": backend,
        "patience": patience, "mining": mining, "augment": {} if augment else None,
    })  # fmt: skip
    check_inputs(config)  # before the bar: a missing log is one line, not a half-drawn bar
    if as_json:
        done = run_train(config, TrainEvents(epoch=lambda record: emit("epoch", **record)))
        emit("summary", **done.summary(), exit_code=0)
        return
    with Progress(console=err_console) as bar:
        task = bar.add_task("training", total=None)

        def step(done: int, total: int, loss: float) -> None:
            bar.update(task, completed=done, total=total, description=f"loss {loss:.3f}")

        result = run_train(config, TrainEvents(step=step, epoch=print_epoch))
    if result.without_positives:
        console.print("[yellow]no scan of these sessions has a positive within "
                      f"{config.positive_m} m (they gave negatives only): "
                      f"{', '.join(result.without_positives)}")  # fmt: skip
    best = "-" if result.best_recall is None else f"{100 * result.best_recall:.1f} %"
    stopped = (
        f"; stopped: {count(patience or 0, 'epoch')} without a better Recall@1"
        if result.stopped_early
        else ""
    )
    which = f"epoch {result.best_epoch}"
    if result.best_epoch == 0:
        which = "the start: no epoch beat it"
    console.print(f"best: {which} (Recall@1 {best}) -> {out}; latest -> {out}.last{stopped}")


weights_app = typer.Typer(help="Named CVTNet weights: --weights NAME, checked by sha256.",
                          no_args_is_help=True)  # fmt: skip


@weights_app.command("list")
def weights_list(as_json: JsonFlag = False) -> None:
    """The known names: where each comes from, its preset, and whether it is here."""
    from cvtstream.models.registry import known_weights, weights_dir

    folder = weights_dir()
    table = Table("name", "preset", "here", "sha256", "source", box=None, pad_edge=False)
    for entry in known_weights().values():
        here = (folder / entry.file).is_file()
        if as_json:
            emit("weights", name=entry.name, preset=entry.preset, here=here, sha256=entry.sha256,
                 source=entry.source, file=str(folder / entry.file))  # fmt: skip
        else:
            table.add_row(entry.name, entry.preset, "yes" if here else "no",
                          (entry.sha256 or "-")[:16], entry.source)  # fmt: skip
    if not as_json:
        console.print(table)
        console.print(f"weights folder: {folder}")


@weights_app.command("add")
def weights_add(
    name: Annotated[str, typer.Argument(help="The name to give (or a known one).")],
    file: Annotated[Path, typer.Argument(help="The checkpoint (*.pth.tar).")],
    preset: Annotated[
        Preset | None,
        typer.Option(help="Projection preset it was trained with (default: the file's own)."),
    ] = None,
    source: Annotated[str, typer.Option(help="Where the file comes from.")] = "",
    as_json: JsonFlag = False,
) -> None:
    """Keep a checkpoint under a name: copied into the weights folder, its sha256 recorded."""
    from cvtstream.models.checkpoints import read_checkpoint
    from cvtstream.models.registry import add_weights

    read_checkpoint(file)  # a CVTNet checkpoint, or a one-line error now rather than at use
    entry = add_weights(name, file, preset=None if preset is None else preset.value,
                        source=source)  # fmt: skip
    if as_json:
        emit("summary", name=entry.name, sha256=entry.sha256, preset=entry.preset, exit_code=0)
        return
    console.print(f"weights {entry.name}: sha256 {entry.sha256}, preset {entry.preset}")


def export(
    out: Annotated[
        Path | None, typer.Option("--out", help="File to write (.pt for TorchScript, .onnx).")
    ] = None,
    target: Annotated[
        Path | None, typer.Argument(help="The same as --out (the older spelling).")
    ] = None,
    weights: Annotated[
        str | None,
        typer.Option(help="CVTNet checkpoint: a file or a name; none: random weights."),
    ] = None,
    fmt: Annotated[ExportFormat, typer.Option("--format", help="Output format.")] = "torchscript",
    batch: Annotated[
        int | None, typer.Option(help="Fixed batch size (ONNX); default: dynamic.")
    ] = None,
) -> None:
    """Export CVTNet for C++ / ROS deployment, checked against the eager model."""
    from cvtstream.models.export import export_model
    from cvtstream.models.registry import resolve_named

    if (out is None) == (target is None):
        raise InvalidArgumentError("give the file to write once: --out FILE")
    named = resolve_named(weights) if weights is not None else None
    path = export_model(named[0] if named else weights, fmt, out or target, batch=batch)  # type: ignore[arg-type]
    console.print(f"wrote {path} ({fmt}, {path.stat().st_size / 1e6:.1f} MB)")

"""The train job: CVTNet trained on a fleet's own logs, resumable, into a released-format
checkpoint. Torch is loaded only when it runs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from pydantic import Field

from cvtstream.training.config import TrainConfig

if TYPE_CHECKING:
    from cvtstream.training.trainer import TrainResult

__all__ = ["TrainEvents", "TrainStage", "run_train"]


class TrainStage(TrainConfig):
    """A pipeline's training: CVTNet trained first (skipped when its checkpoint has all its
    epochs), then the index models named here use it."""

    what: ClassVar[str] = "train stage"

    for_models: list[str] = Field(default_factory=lambda: ["cvtnet"], min_length=1)


@dataclass(frozen=True)
class TrainEvents:
    """Progress: ``step(done, total, loss)`` after each tuple, ``epoch(record)`` after each
    validation (record 0 is the starting weights')."""

    step: Callable[[int, int, float], None] | None = None
    epoch: Callable[[dict[str, Any]], None] | None = None


def run_train(config: TrainConfig, events: TrainEvents | None = None) -> TrainResult:
    from cvtstream.training.trainer import train

    events = events or TrainEvents()
    plain = TrainConfig(**config.model_dump(exclude={"for_models"}))
    return train(plain, on_step=events.step, on_epoch=events.epoch)

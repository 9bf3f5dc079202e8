"""What a training run is asked to do, apart from the trainer: a pipeline definition validates
its ``train:`` stage with it without loading torch."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, field_validator, model_validator

from cvtstream.choices import BevHead, Labels, Mining, Precision, Runtime
from cvtstream.config import Settings
from cvtstream.models.registry import RANDOM_WEIGHTS, resolve_named
from cvtstream.training.augment import Augmentation

__all__ = ["TrainConfig"]


class TrainConfig(Settings):
    """What ``cvtstream train`` does."""

    what: ClassVar[str] = "training config"

    sessions: list[Path] = Field(min_length=1)
    out: Path
    val: list[Path] = Field(default_factory=list)
    epochs: int = Field(default=10, ge=1, le=10_000)
    preset: str = "official-nclt"
    weights: Path | None = None
    bev_head: BevHead = "released"
    labels: Labels = "distance"
    mining: Mining = Field(
        default="random", description="negatives: random (as released), or half the hardest"
    )
    augment: Augmentation | None = Field(
        default=None, description="project each image anew from changed points (None: off)"
    )
    positive_m: float = Field(default=10.0, gt=0)
    negative_m: float = Field(default=25.0, gt=0)
    positives: int = Field(default=6, ge=1)
    negatives: int = Field(default=6, ge=1)
    anchors_every: int = Field(default=5, ge=1)
    max_steps: int | None = Field(default=None, ge=1, description="per epoch")
    margin: float = Field(default=0.5, gt=0)
    lr: float = Field(default=5e-6, gt=0)
    lr_step_epochs: int = Field(default=5, ge=1)
    lr_gamma: float = Field(default=0.9, gt=0, le=1)
    precision: Precision = "auto"
    #: No ``auto`` here: the weights change every epoch, so OpenVINO would convert the network
    #: every epoch (about 5 s), which its faster forward repays only past about 700 scans.
    backend: Runtime = Field(default="torch", description="runtime of the validation embedding")
    val_radius_m: float = Field(default=15.0, gt=0)
    patience: int | None = Field(
        default=None, ge=1, description="stop after this many epochs without a better Recall@1"
    )
    seed: int = 0

    @model_validator(mode="after")
    def _patience_needs_validation(self) -> TrainConfig:
        if self.patience is not None and not self.val:
            raise ValueError("patience stops by validation Recall@1: give validation sessions")
        return self

    @field_validator("weights", mode="before")
    @classmethod
    def _named_weights(cls, weights: Any) -> Any:
        """A registered name (``cvtstream weights list``) is its checked file; ``random`` is
        the untrained start that no weights give too."""
        if weights == RANDOM_WEIGHTS:
            return None
        named = resolve_named(weights) if weights is not None else None
        return weights if named is None else named[0]

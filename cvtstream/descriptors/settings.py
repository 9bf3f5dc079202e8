"""A descriptor's settings: which one and how it embeds (:class:`DescriptorSettings`), and how
a re-ranked one is searched (:class:`RerankSettings`, a match run's ``rerank`` section)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Final, Literal

from pydantic import Field, TypeAdapter, ValidationError, field_validator, model_validator

from cvtstream.choices import Backend, BevHead, Precision
from cvtstream.config import Settings, describe
from cvtstream.models import scancontext
from cvtstream.models.registry import RANDOM_WEIGHTS, resolve_named
from cvtstream.projection import ProjectionConfig, preset

if TYPE_CHECKING:
    from cvtstream.descriptors.base import Descriptor, Embedding

__all__ = ["DEFAULT_PRESET", "DescriptorSettings", "RerankSettings"]

#: The preset of weights that record none (the released ones).
DEFAULT_PRESET: Final = "official-nclt"


def _entry(name: str) -> Descriptor | None:
    from cvtstream.descriptors import DESCRIPTORS

    return DESCRIPTORS.get(name)


class DescriptorSettings(Settings):
    """Which descriptor, and how it embeds. CVTNet's settings (weights, preset, precision,
    backend, BEV head) are the everyday ones and sit here flat, as the command line gives them;
    another descriptor's own go under ``options``, typed by its entry's ``options_type``."""

    what: ClassVar[str] = "descriptor settings"

    descriptor: str = Field(default="cvtnet", description="a name of cvtstream.descriptors")
    weights: Literal["random"] | Path | None = Field(
        default=None, description="a checkpoint, a registered name, or random (untrained)"
    )
    precision: Precision = "auto"
    backend: Backend = "auto"
    preset: str = Field(
        default=DEFAULT_PRESET,
        description="default: the one the weights were trained with, else official-nclt",
    )
    force_preset: bool = Field(
        default=False, strict=True, description="project with a preset the weights contradict"
    )
    bev_head: BevHead | None = None
    threads: int | None = Field(default=None, ge=1, le=256)
    options: dict[str, Any] = Field(
        default_factory=dict,
        description="the descriptor's own settings (Scan Context: rings, sectors, max_range, "
        "z_offset), every one filled in",
    )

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

    @model_validator(mode="before")
    @classmethod
    def _own_options(cls, data: Any) -> Any:
        """``options`` checked by the descriptor's own settings type, and completed with its
        defaults (so the metadata and a worker's copy hold every value)."""
        if not isinstance(data, dict):
            return data
        entry = _entry(data.get("descriptor", cls.model_fields["descriptor"].default))
        given = data.get("options") or {}
        if entry is None or not isinstance(given, dict):
            return data  # refused by the fields' own checks
        if entry.options_type is None:
            if given:
                raise ValueError(f"options: descriptor {entry.name} takes none")
            return data
        try:
            parsed = TypeAdapter(entry.options_type).validate_python(given)
        except ValidationError as exc:
            raise ValueError(f"options: {describe(exc)}") from None
        return {**data, "options": dataclasses.asdict(parsed)}

    @field_validator("descriptor")
    @classmethod
    def _known_descriptor(cls, name: str) -> str:
        if _entry(name) is None:
            from cvtstream.descriptors import DESCRIPTORS

            raise ValueError(f"no descriptor {name!r} (known: {', '.join(DESCRIPTORS)})")
        return name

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
    def entry(self) -> Descriptor:
        """The descriptor's registry entry."""
        from cvtstream.descriptors import DESCRIPTORS

        return DESCRIPTORS[self.descriptor]

    @property
    def checkpoint(self) -> Path | None:
        """The weights file to load; None for an untrained CVTNet (``weights: random``)."""
        return self.weights if isinstance(self.weights, Path) else None

    def check_weights(self) -> None:
        """Refuse settings the descriptor cannot embed with (CVTNet without weights), before
        any work."""
        self.entry.check(self)

    def projection(self) -> ProjectionConfig:
        return preset(self.preset)

    def load(self) -> Embedding:
        """The descriptor's model and projection, loaded."""
        return self.entry.load(self)


class RerankSettings(Settings):
    """How a re-ranked method searches: ``candidates`` first-stage keys per query, and for Scan
    Context which column shifts its distance is minimised over."""

    what: ClassVar[str] = "re-ranking settings"

    candidates: int = Field(default=10, ge=1, le=1000, description="keys re-scored per query")
    shift_search: scancontext.ShiftSearch = Field(
        default="all", description="all: every column shift; sector-key: the release's fast "
        "alignment by sector key, then shifts within search_ratio of a turn"
    )  # fmt: skip
    search_ratio: float = Field(default=scancontext.SEARCH_RATIO, gt=0, le=1)

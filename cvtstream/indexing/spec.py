"""How a unit's scans become descriptors: the descriptor's settings, and how its logs are read
and batched."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field

from cvtstream.descriptors import DESCRIPTORS
from cvtstream.descriptors.settings import DescriptorSettings
from cvtstream.errors import ConfigError
from cvtstream.sources.pose_source import Auto, PoseSourceSetting

__all__ = ["IndexSpec"]


class IndexSpec(DescriptorSettings):
    """How scans become descriptors: everything a worker needs, and nothing it does not."""

    what: ClassVar[str] = "index settings"

    batch_size: int = Field(default=8, strict=True, ge=1, le=1024)
    poses: PoseSourceSetting = Auto()
    world_frame: str | None = None

    @classmethod
    def of_index(cls, index_dir: str | Path, backend: str = "auto") -> IndexSpec:
        """The settings an index's descriptors were made with, from its parts' metadata: to
        embed new scans (queries, turned scans, more logs) the way its rows were embedded."""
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
        entry = DESCRIPTORS.get(descriptor["model"])
        if entry is None:
            raise ConfigError(f"{index_dir} holds descriptors of {descriptor['model']!r}, a "
                              "descriptor this cvtstream does not know")  # fmt: skip
        return cls(**entry.settings_of(meta, backend))

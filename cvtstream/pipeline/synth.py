"""The synth job: a simulated fleet, sessions driving one procedural town, as MCAP logs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, ClassVar

from cvtstream.synth.fleet import FleetConfig, SessionLog

__all__ = ["SynthResult", "SynthStage", "run_synth"]


class SynthStage(FleetConfig):
    """A simulated fleet and the folder its logs go to."""

    what: ClassVar[str] = "synth stage"

    out: Path

    def written(self) -> bool:
        """Whether the folder already holds a log per session (a pipeline then skips it)."""
        have = sorted(self.out.glob("*.mcap")) if self.out.is_dir() else []
        return len(have) >= (self.sessions if self.frames is None else len(self.frames))


@dataclass(frozen=True)
class SynthResult:
    """The logs written, one per session."""

    logs: list[SessionLog]

    def summary(self) -> dict[str, Any]:
        return {"logs": [{
            "path": str(log.path), "kind": log.kind, "scans": log.scans,
            "route_m": log.route_m, "lane": log.lane,
            "start": datetime.fromtimestamp(log.start_ns / 1e9, tz=timezone.utc).isoformat(),
        } for log in self.logs]}  # fmt: skip


def run_synth(stage: SynthStage, progress: Callable[[int], None] | None = None) -> SynthResult:
    """Write every session; ``progress`` is called with 1 after each scan."""
    from cvtstream.synth.fleet import write_fleet

    config = FleetConfig(**stage.model_dump(exclude={"out"}, exclude_unset=True))
    return SynthResult(write_fleet(stage.out, config, progress=progress))

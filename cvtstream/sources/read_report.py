"""What reading a log found, in one type from the reader to the index manifest and the CLI.

The reader fills a :class:`LogReport` as it goes; the indexer writes it into each unit's
manifest entry (:meth:`LogReport.record`) and reads it back (:meth:`LogReport.from_record`);
``--json`` prints :meth:`LogReport.summary`.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from typing import Annotated, Any, Final

from pydantic import (
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    TypeAdapter,
    ValidationError,
)
from pydantic.dataclasses import dataclass as checked_dataclass

from cvtstream.config import describe
from cvtstream.errors import InvalidArgumentError
from cvtstream.sources.mcap_log import Damage

__all__ = ["LogReport", "ReadReport"]

log = logging.getLogger("cvtstream.sources")

_MAX_PROBLEMS_KEPT: Final = 20


def _damage(value: object) -> Damage:
    if isinstance(value, Damage):
        return value
    if isinstance(value, str):
        return Damage.parse(value)
    raise InvalidArgumentError(f"a damage entry is its text, got {type(value).__name__}")


#: Damage kept as the object, written as its text.
_DamageEntry = Annotated[Damage, PlainValidator(_damage), PlainSerializer(str, return_type=str)]


@checked_dataclass(config=ConfigDict(extra="forbid"))
class LogReport:
    """What happened while reading one log (or the part of it one index unit reads).

    A dataclass checked where it is built or read back, not on assignment: the reader bumps
    its counters once per message.
    """

    path: str
    session: str
    mode: str | None = None
    scans: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    problems: list[str] = field(default_factory=list)
    damage: list[_DamageEntry] = field(default_factory=list)
    without_pose: Counter[str] = field(default_factory=Counter)
    pose_sources: Counter[str] = field(default_factory=Counter)
    nonfinite_points: int = 0
    no_return_points: int = 0
    error: str | None = None
    messages: Annotated[int, Field(exclude=True)] = 0
    #: Also log each problem as it is found (off where the caller lists them at the end).
    echo: Annotated[bool, Field(exclude=True)] = True

    def problem(self, category: str, message: str) -> None:
        self.skipped[category] += 1
        if len(self.problems) < _MAX_PROBLEMS_KEPT:
            self.problems.append(message)
        if self.echo:
            log.warning(message)

    @property
    def ok(self) -> bool:
        return self.error is None and not self.damage

    def summary(self) -> dict[str, Any]:
        """The report as JSON types: the log, its session, then every count."""
        out: dict[str, Any] = _ADAPTER.dump_python(self, mode="json")
        return out

    def record(self) -> dict[str, Any]:
        """What a manifest entry keeps: the summary less the log and session (the entry's
        unit names them)."""
        out: dict[str, Any] = _ADAPTER.dump_python(self, mode="json", exclude={"path", "session"})
        return out

    @classmethod
    def from_record(cls, record: dict[str, Any], *, path: str, session: str) -> LogReport:
        """The report a :meth:`record` came from; a record that is not one is an
        InvalidArgumentError."""
        try:
            return _ADAPTER.validate_python({**record, "path": path, "session": session})
        except ValidationError as exc:
            raise InvalidArgumentError(f"{path}: invalid read report: {describe(exc)}") from exc


_ADAPTER: Final = TypeAdapter(LogReport)


@dataclass
class ReadReport:
    """Every log one reader read, and the paths that named none; an index run keeps one per
    log, of the units it was cut into (one per point cloud topic, or per part of a large
    log)."""

    logs: list[LogReport] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)

    @property
    def scans(self) -> int:
        return sum(r.scans for r in self.logs)

    @property
    def failed(self) -> list[str]:
        return self.missing + [f"{r.path}: {r.error}" for r in self.logs if r.error]

    @property
    def sessions(self) -> list[str]:
        return list(dict.fromkeys(r.session for r in self.logs))

    @property
    def skipped(self) -> Counter[str]:
        return sum((r.skipped for r in self.logs), Counter())

    @property
    def without_pose(self) -> int:
        """Scans without a pose, whatever the reason."""
        return sum(sum(r.without_pose.values()) for r in self.logs)

    @property
    def damage(self) -> list[Damage]:
        """Each problem once, though the units of a log may each meet it."""
        return list(dict.fromkeys(d for r in self.logs for d in r.damage))

    @property
    def problems(self) -> list[str]:
        """Messages skipped, the first few of each log."""
        return [p for r in self.logs for p in r.problems]

    def summary(self) -> dict[str, Any]:
        """The totals as JSON types: what an index run reports of each log."""
        return {
            "sessions": self.sessions,
            "scans": self.scans,
            "skipped": dict(self.skipped),
            "without_pose": self.without_pose,
            "damage": [str(d) for d in self.damage],
        }

"""Where scans' poses come from: the typed pose source a user's string names.

``auto``, ``tf``, ``topic:/name``, ``navsatfix:/name``, ``none``, or a pose file (``file:PATH``,
or the path of an existing file) is parsed once, by :func:`parse_pose_source`, where the
settings are read; ``str()`` of a source gives back the string it was parsed from.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, ClassVar

from pydantic import PlainSerializer, PlainValidator

from cvtstream.errors import ConfigError

__all__ = [
    "Auto",
    "FromFile",
    "NavSatFix",
    "NoPoses",
    "PoseSource",
    "PoseSourceSetting",
    "Tf",
    "Topic",
    "TrackedSource",
    "parse_pose_source",
]


@dataclass(frozen=True)
class Auto:
    """tf when the scan's frame is in the tf tree, else a pose topic, else a NavSatFix topic."""

    def __str__(self) -> str:
        return "auto"


@dataclass(frozen=True)
class Tf:
    """The tf tree."""

    def __str__(self) -> str:
        return "tf"


@dataclass(frozen=True)
class Topic:
    """One pose topic (PoseStamped, PoseWithCovarianceStamped or Odometry)."""

    name: str
    prefix: ClassVar[str] = "topic:"

    def __str__(self) -> str:
        return f"{self.prefix}{self.name}"


@dataclass(frozen=True)
class NavSatFix:
    """One NavSatFix topic: east-north-up metres from its first fix."""

    name: str
    prefix: ClassVar[str] = "navsatfix:"

    def __str__(self) -> str:
        return f"{self.prefix}{self.name}"


@dataclass(frozen=True)
class NoPoses:
    """Scans without poses."""

    def __str__(self) -> str:
        return "none"


@dataclass(frozen=True)
class FromFile:
    """A pose file (KITTI, TUM, CSV); ``prefixed`` when it was spelled ``file:PATH``."""

    path: str
    prefixed: bool = False
    prefix: ClassVar[str] = "file:"

    def __str__(self) -> str:
        return f"{self.prefix}{self.path}" if self.prefixed else self.path


TrackedSource = Auto | Tf | Topic | NavSatFix | NoPoses
"""The sources a :class:`~cvtstream.sources.pose_tracker.PoseTracker` follows in a log."""

PoseSource = TrackedSource | FromFile

_KEYWORDS: dict[str, PoseSource] = {"auto": Auto(), "tf": Tf(), "none": NoPoses()}


def parse_pose_source(text: str | Path | PoseSource) -> PoseSource:
    """The pose source ``text`` names; raises ConfigError for one it does not.

    A ``file:`` prefix, a :class:`~pathlib.Path` or the path of an existing file is a pose
    file; anything else must be one of the keywords or a ``topic:`` / ``navsatfix:`` name.
    """
    if isinstance(text, Auto | Tf | Topic | NavSatFix | NoPoses | FromFile):
        return text
    if isinstance(text, Path):
        return FromFile(str(text))
    if text.startswith(FromFile.prefix):
        return FromFile(text.removeprefix(FromFile.prefix), prefixed=True)
    if Path(text).is_file():
        return FromFile(text)
    if text in _KEYWORDS:
        return _KEYWORDS[text]
    for kind in (Topic, NavSatFix):
        if text.startswith(kind.prefix) and len(text) > len(kind.prefix):
            return kind(text.removeprefix(kind.prefix))
    raise ConfigError(
        f"pose source {text!r}: expected 'auto', 'tf', 'topic:/name', 'navsatfix:/name' or 'none'"
    )


def _validated(value: object) -> PoseSource:
    """Pydantic's view of :func:`parse_pose_source`: its refusals become field errors."""
    if not isinstance(value, str | Path | Auto | Tf | Topic | NavSatFix | NoPoses | FromFile):
        raise ValueError(f"pose source must be a string, got {type(value).__name__}")
    try:
        return parse_pose_source(value)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None


PoseSourceSetting = Annotated[
    PoseSource, PlainValidator(_validated), PlainSerializer(str, return_type=str)
]
"""A settings field holding a pose source: parsed from its string, written back as it."""

"""The project's exceptions: one small hierarchy, so callers catch what they can handle.

Library code raises these; only the CLI turns them into one-line messages and exit codes.
"""

from __future__ import annotations

from pathlib import Path


class CvtstreamError(Exception):
    """Base of every error the library raises on purpose."""


class ConfigError(CvtstreamError):
    """A setting, preset or pipeline definition is invalid."""


class SettingsError(ConfigError):
    """Settings that fail validation: ``what`` they are ("match stage") and ``problems``, one
    ``field: message`` per problem, so a caller can word the message for its own audience."""

    def __init__(self, what: str, problems: str) -> None:
        self.what = what
        self.problems = problems
        super().__init__(f"invalid {what}: {problems}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:  # crosses process boundaries whole
        return (type(self), (self.what, self.problems))


class InvalidArgumentError(CvtstreamError, ValueError):
    """A library call got a value it cannot use (a wrong array shape, an unknown name)."""


class FileError(CvtstreamError):
    """An error about one file: ``path`` names it, so the message always says which."""

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:  # crosses process boundaries whole
        return (type(self), (self.path, self.reason))


class SourceError(FileError):
    """An input (log, pose file, dataset folder) cannot be used as it is."""


class OutputError(FileError):
    """An output cannot be written (disk full, a file size limit, no permission).

    Nothing partial is left under the output's name, so a later run continues.
    """


class LogNotFoundError(SourceError):
    """A log an index names is not where its stored path (or ``--logs``) leads; ``tried``
    lists where it was looked for, first the most likely."""

    def __init__(self, path: object, reason: str, tried: list[Path] | None = None) -> None:
        super().__init__(path, reason)
        self.tried = list(tried or [Path(str(path))])


class NotMcapError(SourceError):
    """The file is not an MCAP log at all (empty, wrong magic, a directory)."""


class MessageDecodeError(CvtstreamError):
    """One message could not be decoded; the reader skips it and goes on.

    Raised without file context by the decoders; the reader adds where it happened.
    """


class PointCloudLayoutError(MessageDecodeError):
    """A point cloud's fields, steps or data length contradict each other."""


class PoseFileError(SourceError):
    """An external pose file cannot be parsed."""


class ModelError(CvtstreamError):
    """A model cannot be built or run as asked (unknown precision, wrong input shape)."""


class CheckpointError(ModelError, FileError):
    """A weights file is missing, damaged, unsafe or does not fit the model.

    The message names the file and, for a mismatch, the keys that differ.
    """

"""What reading finds wrong in a log: each problem with its byte offset, collected per pass."""

from __future__ import annotations

import re
from dataclasses import dataclass

from cvtstream.errors import InvalidArgumentError


class DamagedRecord(Exception):
    """A record cannot be trusted. Carries the byte offset for the report."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


@dataclass(frozen=True)
class Damage:
    """One problem found in a log, where it is, and whether reading stopped there.

    ``offset`` is None where a log has no byte offsets to give (a bag read through its
    library): the reason then says where.
    """

    offset: int | None
    reason: str
    stopped: bool

    def __str__(self) -> str:
        what = "reading stopped" if self.stopped else "skipped"
        at = "" if self.offset is None else f"byte {self.offset}: "
        return f"{at}{self.reason} ({what})"

    @classmethod
    def parse(cls, text: str) -> Damage:
        """The Damage whose ``str()`` is ``text`` (reports keep damage as text on disk)."""
        found = _TEXT.fullmatch(text)
        if found is None:
            raise InvalidArgumentError(f"not a damage entry: {text!r}")
        offset = None if found[1] is None else int(found[1])
        return cls(offset, found[2], found[3] == "reading stopped")


_TEXT = re.compile(r"(?:byte (\d+): )?(.*) \((skipped|reading stopped)\)", re.DOTALL)


class DamageLog:
    """The damage of one pass over a log, appended to ``found`` in the order it is met.

    Messages on channels never defined (their Channel record was in damaged data) are counted
    and reported once, by :meth:`close`, where the first of them is.
    """

    def __init__(self, found: list[Damage]) -> None:
        self.found = found
        self._orphans = 0
        self._first_orphan: int | None = None

    def report(self, offset: int, reason: str, *, stopped: bool) -> None:
        self.found.append(Damage(offset, reason, stopped))

    def orphan(self, offset: int) -> None:
        self._orphans += 1
        if self._first_orphan is None:
            self._first_orphan = offset

    def close(self) -> None:
        if self._first_orphan is not None:
            self.report(
                self._first_orphan,
                f"{self._orphans} messages from here on are on channels never defined (their "
                "Channel records were in damaged or missing data); skipped",
                stopped=False,
            )

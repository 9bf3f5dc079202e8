"""How commands print: rich consoles for people, JSON lines for programs, progress bars."""

from __future__ import annotations

import json
import sys
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console

if TYPE_CHECKING:
    from rich.progress import Progress

# Piped output (CI logs, `| less`) gets wide tables instead of rich's 80-column default.
console = Console(width=None if sys.stdout.isatty() else 160)
err_console = Console(stderr=True, soft_wrap=True)

#: ``--json`` on a command: one JSON object per line on stdout, each with an ``event``.
JsonFlag = Annotated[
    bool,
    typer.Option("--json", help="JSON lines on stdout: an object per event, then a summary; "
                 "errors too."),
]  # fmt: skip


def plain(value: Any) -> Any:
    """``value`` as JSON can hold it, all the way down: NaN (a metric with nothing to judge
    by) becomes null, paths text, tuples and sets lists, numpy scalars numbers."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [plain(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str | bytes):  # numpy scalars
        value = value.item()
    if isinstance(value, float) and value != value:
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)


def emit(event: str, **fields: Any) -> None:
    """One JSON object on one line of stdout, flushed (a reader sees it as it happens)."""
    line = json.dumps(plain({"event": event, **fields}), allow_nan=False)
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def wants_json() -> bool:
    """Whether the command line asked for JSON (read before parsing, for usage errors)."""
    return "--json" in sys.argv[1:]


def count(n: int, noun: str, plural: str | None = None) -> str:
    """``n noun`` in the right number: "1 query session", "2 query sessions"."""
    return f"{n} {noun if n == 1 else plural or noun + 's'}"


def fixed(value: float, digits: int = 2) -> str:
    """``value`` with ``digits`` decimals, never ``-0.00``: a coordinate a hair below zero is
    zero as printed."""
    text = f"{value:.{digits}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def ns_to_s(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e9:.3f}"


def command_line() -> str:
    """The command as run, for a report's provenance."""
    import shlex

    return shlex.join(["cvtstream", *sys.argv[1:]])


def progress_bar() -> Progress:
    """A bar per task on stderr: scans done, scans/s, time left."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        Task,
        TaskProgressColumn,
        TextColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class _Rate(TextColumn):
        def render(self, task: Task) -> Text:
            speed = task.finished_speed or task.speed
            return Text(f"{speed:.1f} scans/s" if speed else "", style="cyan")

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        _Rate(""),
        TimeRemainingColumn(),
        console=err_console,
    )

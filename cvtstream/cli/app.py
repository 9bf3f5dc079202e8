"""The typer application, its global options, and the single exit point mapping the library's
errors to one line and an exit code."""

from __future__ import annotations

import logging
import sys
import warnings
from typing import Annotated, Any

import typer
from typer.core import TyperGroup, TyperOption

from cvtstream.cli.output import console, emit, err_console, wants_json
from cvtstream.errors import ConfigError, CvtstreamError, InvalidArgumentError, SettingsError

app = typer.Typer(
    name="cvtstream",
    help="LiDAR place recognition (CVTNet) over MCAP fleet logs.",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion for bash, zsh, fish
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


class _OneLine(logging.Formatter):
    """``warning: FILE: what is wrong`` on one line: greppable, never wrapped."""

    def format(self, record: logging.LogRecord) -> str:
        return f"{record.levelname.lower()}: {record.getMessage()}"


def _setup_logging(verbose: bool) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_OneLine())
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, handlers=[handler], force=True
    )

    def show(message: Warning | str, *_: object, **__: object) -> None:
        logging.getLogger("cvtstream").warning(str(message))

    warnings.showwarning = show  # library warnings print as the same one-liners


def _version(value: bool) -> None:
    if value:
        from cvtstream import __version__

        console.print(f"cvtstream {__version__}")
        raise typer.Exit(0)


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Say more.")] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    _setup_logging(verbose)


def _error(message: str, code: int) -> None:
    """One line on stderr, and with --json the same as an ``error`` object on stdout."""
    from rich.markup import escape

    err_console.print(f"[red]error:[/] {escape(message)}", highlight=False)
    if wants_json():
        emit("error", message=message, exit_code=code)
    sys.exit(code)


_typer_display_type = TyperOption.display_type_rich


def _display_type(self: TyperOption, ctx: Any) -> str | None:
    """A flag's type column is empty: typer gives every boolean option ``<bool>``, as if it took
    a value (``--json <bool>``)."""
    return None if self.is_flag else _typer_display_type(self, ctx)


TyperOption.display_type_rich = _display_type  # type: ignore[method-assign]


def _reflowed(text: str) -> str:
    """Each paragraph on one line, for the terminal to wrap: rich markup mode keeps a
    docstring's line breaks, so its paragraphs printed broken mid-sentence."""
    return "\n\n".join(" ".join(p.split()) for p in text.split("\n\n"))


def _literal_help(command: Any) -> Any:
    """``command`` and its subcommands with help text shown as written, not read as rich
    markup, which took ``[optimize]`` in ``pip install 'cvtstream[optimize]'`` for a style."""
    from rich.markup import escape

    for attr in ("help", "short_help", "epilog"):
        text = getattr(command, attr, None)
        if text:
            setattr(command, attr, escape(_reflowed(text)))
    for param in command.params:
        if isinstance(param, TyperOption) and param.help:
            param.help = escape(param.help)
    if isinstance(command, TyperGroup):
        for sub in command.commands.values():
            _literal_help(sub)
    return command


def main() -> None:
    """Console entry point: library errors become one line; exit 2 for usage, 1 for inputs."""
    try:
        code = _literal_help(typer.main.get_command(app))(
            prog_name="cvtstream", standalone_mode=False
        )
    except typer.Abort:  # ^C at a prompt
        sys.exit(130)
    except typer.TyperException as exc:  # usage errors: click's boxed report as one line
        ctx = getattr(exc, "ctx", None)
        where = ctx.command_path if ctx is not None else "cvtstream"
        if exc.format_message():  # empty when the help was shown instead (no arguments)
            _error(f"{exc.format_message()} (see {where} --help)", getattr(exc, "exit_code", 2))
        sys.exit(getattr(exc, "exit_code", 2))
    except SettingsError as exc:  # options refused: say so without the pipeline's "stage"
        what = "settings" if exc.what.endswith("stage") else exc.what
        _error(f"invalid {what}: {exc.problems}", 2)
    except (ConfigError, InvalidArgumentError) as exc:
        _error(str(exc), 2)
    except CvtstreamError as exc:
        _error(str(exc), 1)
    sys.exit(code if isinstance(code, int) else 0)

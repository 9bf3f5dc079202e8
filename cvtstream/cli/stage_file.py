"""``--config FILE``: a command's settings from a stage YAML, as a pipeline's section spells
them, so that only the everyday fields need options. Options given on the command line win
over the file; options left at their defaults do not."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer

from cvtstream.errors import ConfigError, SettingsError

if TYPE_CHECKING:  # pydantic loads when a command validates, not for --help
    from cvtstream.config import Settings

__all__ = ["ConfigFile", "LogsRoot", "layered", "validated"]

ConfigFile = Annotated[
    Path | None,
    typer.Option(
        "--config",
        help="Stage YAML: this command's settings as a pipeline's section holds them "
        "(every field, the rarely changed ones too); options given here win.",
        dir_okay=False,
    ),
]

LogsRoot = Annotated[
    Path | None,
    typer.Option(
        "--logs",
        help="The folder that holds the indexed logs now, if they moved since indexing "
        "(the fleet folder given to index, or one above it).",
        file_okay=False,
    ),
]

S = TypeVar("S", bound="Settings")


def _read(path: Path) -> dict[str, Any]:
    from cvtstream.config import load_yaml_file

    data = load_yaml_file(path)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a stage file is a mapping of settings")
    return data


def layered(
    ctx: typer.Context, config: Path | None, options: dict[str, tuple[str, Any]]
) -> dict[str, Any]:
    """The file's fields, then each option given on the command line (or that the file leaves
    out) at its dotted field, keyed by parameter name: ``{"workers": ("engine.workers", 2)}``."""
    fields = _read(config) if config is not None else {}
    for param, (dotted, value) in options.items():
        *parents, leaf = dotted.split(".")
        where = fields
        for part in parents:
            inner = where.get(part)
            where = where.setdefault(part, {}) if inner is None else inner
            if not isinstance(where, dict):
                raise ConfigError(f"{config}: {part} is a mapping of settings")
        source = ctx.get_parameter_source(param)
        given = source is not None and source.name != "DEFAULT"
        if given or leaf not in where:
            where[leaf] = value
    return fields


def validated(model: type[S], config: Path | None, fields: dict[str, Any]) -> S:
    """``model`` of the layered fields; an invalid one is refused naming the file."""
    try:
        return model.model_validate(fields)
    except SettingsError as exc:  # "invalid match stage": a pipeline's word, not the CLI's
        where = f"{config}: " if config is not None else ""
        raise ConfigError(f"{where}invalid settings: {exc.problems}") from exc
    except ConfigError as exc:
        raise ConfigError(f"{config}: {exc}" if config is not None else str(exc)) from exc

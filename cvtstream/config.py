"""Typed, validated settings: the base model every config section uses, and preset files.

Settings are pydantic models that refuse unknown keys and raise
:class:`~cvtstream.errors.ConfigError` with one line per problem (``field: message``), so a
typo in a YAML file or a CLI value reads as what it is. Presets are data: YAML files shipped in
``cvtstream/presets/``, one mapping per name, parsed once per process.
"""

from __future__ import annotations

import contextvars
import functools
import importlib.resources
import re
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from cvtstream.errors import ConfigError, SettingsError

__all__ = ["Settings", "describe", "load_presets", "load_yaml", "load_yaml_file", "pick"]


#: What pydantic puts before a validator's own message: the message says it all.
_PREFIXES = ("Value error, ", "Assertion failed, ")
#: A location part naming a union member's schema ("lax-or-strict[...]", "literal['random']"):
#: pydantic's internals, not a field the user wrote.
_SCHEMA_TAG = re.compile(r"^[a-z][a-z0-9_-]*\[.*\]$")


def describe(exc: ValidationError) -> str:
    """One line per problem, ``field: message``, instead of pydantic's multi-line report: no
    "Value error, " before a validator's message, no union member tags in the location, and a
    union's refusals of one field as one problem ("... or ...")."""
    problems: dict[str, list[str]] = {}
    for err in exc.errors():
        loc = [str(p) for p in err["loc"] if not (isinstance(p, str) and _SCHEMA_TAG.match(p))]
        msg = str(err["msg"])
        for prefix in _PREFIXES:
            msg = msg.removeprefix(prefix)
        said = problems.setdefault(".".join(loc), [])
        if msg not in said:
            said.append(msg)
    return "; ".join(
        f"{where}: {' or '.join(msgs)}" if where else " or ".join(msgs)
        for where, msgs in problems.items()
    )


class Settings(BaseModel):
    """Frozen (so configs can key caches and be shared), strict about unknown keys."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    #: What error messages call this kind of settings ("projection config", ...).
    what: ClassVar[str] = "settings"

    def __init__(self, **data: Any) -> None:
        # Sections nested in other settings are built through this __init__ too: only the
        # outermost turns pydantic's error into one ConfigError, so locations stay whole
        # ("index.engine.kind: ...").
        token = _DEPTH.set(_DEPTH.get() + 1)
        try:
            super().__init__(**data)
        except ValidationError as exc:
            if _DEPTH.get() > 1:
                raise
            raise SettingsError(self.what, describe(exc)) from exc
        finally:
            _DEPTH.reset(token)


S = TypeVar("S", bound=Settings)
_DEPTH: contextvars.ContextVar[int] = contextvars.ContextVar("settings_depth", default=0)


class _StrictLoader(yaml.SafeLoader):
    """YAML's safe loader, except that a key given twice is an error: PyYAML keeps the last
    silently, so a repeated section would quietly replace the first."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} is given twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_yaml(text: str) -> Any:
    """Safe YAML (no objects constructed) that refuses duplicate keys; raises yaml.YAMLError."""
    return yaml.load(text, Loader=_StrictLoader)  # a SafeLoader: no objects constructed


def load_yaml_file(path: Path) -> Any:
    """:func:`load_yaml` of a user's file; a file that cannot be read or parsed is a one-line
    ConfigError naming it."""
    try:
        return load_yaml(path.read_text("utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}".replace("\n", " ")) from exc


@functools.cache
def _read(filename: str) -> Any:
    text = importlib.resources.files("cvtstream").joinpath("presets", filename).read_text("utf-8")
    try:
        return load_yaml(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"presets/{filename}: not valid YAML: {exc}") from exc


def read_preset_file(filename: str) -> Any:
    """The parsed contents of ``cvtstream/presets/<filename>`` (cached: do not mutate)."""
    return _read(filename)


def load_presets(filename: str, model: type[S]) -> dict[str, S]:
    """Every preset of ``cvtstream/presets/<filename>``, by name, validated as ``model``."""
    data = _read(filename)
    if not isinstance(data, dict):
        raise ConfigError(f"presets/{filename}: expected a mapping of preset name to settings")
    out: dict[str, S] = {}
    for name, fields in data.items():
        if not isinstance(fields, dict):
            raise ConfigError(f"presets/{filename}: preset {name!r} is not a mapping")
        try:
            out[str(name)] = model(**fields)
        except ConfigError as exc:
            raise ConfigError(f"presets/{filename}: preset {name!r}: {exc}") from exc
    return out


def pick(presets: dict[str, S], name: str, what: str) -> S:
    """The named preset; an unknown name is a ConfigError listing the known ones."""
    try:
        return presets[name]
    except KeyError:
        known = ", ".join(sorted(presets))
        raise ConfigError(f"unknown {what} {name!r}; known presets: {known}") from None

"""Weights by name: ``--weights NAME`` finds a checkpoint in the user's weights folder, checked.

Names come from the packaged ``presets/weights.yaml`` and from the folder's own
``registry.json``, which :func:`add_weights` writes. Each entry names a file, its sha256 and the
projection preset it was trained with. A file whose hash is not the entry's is refused, and so
is a name without a file, so a name never silently means other weights. Where the packaged
entry cannot know the hash (files hosted elsewhere), the hash recorded when the file was added
is the one checked from then on.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

from cvtstream.atomic import atomic_file, write_text_atomic
from cvtstream.config import read_preset_file
from cvtstream.errors import ConfigError

__all__ = [
    "RANDOM_WEIGHTS", "NamedWeights", "add_weights", "known_weights", "resolve_named",
    "resolve_weights", "weights_dir",
]  # fmt: skip

CACHE_ENV = "CVTSTREAM_CACHE"
#: Not a name: ``weights: random`` is an untrained CVTNet (seeded), asked for by name, never by
#: leaving the weights out.
RANDOM_WEIGHTS: Final = "random"
_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyz0123456789-_.")


@dataclass(frozen=True)
class NamedWeights:
    name: str
    file: str
    sha256: str | None
    source: str
    preset: str


def weights_dir() -> Path:
    """Where named weights live: ``$CVTSTREAM_CACHE/weights`` or the user's cache folder."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]) / "weights"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "cvtstream" / "weights"


def _registry_path() -> Path:
    return weights_dir() / "registry.json"


def _added() -> dict[str, dict[str, Any]]:
    path = _registry_path()
    if not path.is_file():
        return {}
    try:
        value: dict[str, dict[str, Any]] = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable weights registry ({exc})") from exc
    return value


def known_weights() -> dict[str, NamedWeights]:
    """Every name: the packaged ones, with what was added on this machine over them."""
    out = {str(name): NamedWeights(name=str(name), **fields)
           for name, fields in (read_preset_file("weights.yaml") or {}).items()}  # fmt: skip
    for name, fields in _added().items():
        out[name] = NamedWeights(**fields)
    return out


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def resolve_weights(name: str) -> tuple[Path, NamedWeights] | None:
    """The checked file of a weights name, or None when ``name`` names no weights."""
    entry = known_weights().get(name)
    if entry is None:
        return None
    path = weights_dir() / entry.file
    if not path.is_file():
        raise ConfigError(
            f"weights {name!r} ({entry.source}) are not in {weights_dir()}: get the file and run "
            f"cvtstream weights add {name} FILE"
        )
    recorded = entry.sha256  # an added entry, over a packaged one, holds the hash it recorded
    if recorded is None:
        raise ConfigError(f"weights {name!r}: no sha256 to check {path} against; run "
                          f"cvtstream weights add {name} FILE")  # fmt: skip
    actual = sha256_of(path)
    if actual != recorded:
        raise ConfigError(
            f"{path}: sha256 {actual[:16]}... is not the {recorded[:16]}... that weights "
            f"{name!r} must have; the file changed or is other weights: refused"
        )
    return path, entry


def resolve_named(value: Any) -> tuple[Path, NamedWeights] | None:
    """:func:`resolve_weights` for a setting that may be a path: an existing file, or
    anything but a bare name, is a path (None)."""
    text = str(value)
    if Path(text).exists() or "/" in text or text.endswith((".tar", ".pth", ".pt")):
        return None
    return resolve_weights(text)


def add_weights(
    name: str, file: Path, *, preset: str | None = None, source: str = ""
) -> NamedWeights:
    """Copy ``file`` into the weights folder under ``name`` and record its hash.

    A packaged name keeps its file name, source and preset, and a known hash must match. A
    checkpoint that records the preset it was trained with is entered with that one (another
    ``preset`` is refused).
    """
    from cvtstream.models.checkpoints import preset_for
    from cvtstream.projection.presets import preset as check_preset

    if not name or set(name) - _NAME_CHARS:
        raise ConfigError(f"weights name {name!r}: use lower-case letters, digits and - _ .")
    if name == RANDOM_WEIGHTS:
        raise ConfigError(f"weights name {name!r} means an untrained CVTNet: choose another")
    if not file.is_file():
        raise ConfigError(f"{file}: no such weights file")
    packaged = known_weights().get(name)
    digest = sha256_of(file)
    if packaged is not None and packaged.sha256 and packaged.sha256 != digest:
        raise ConfigError(f"{file}: sha256 {digest[:16]}... is not the {packaged.sha256[:16]}... "
                          f"of weights {name!r}: refused")  # fmt: skip
    chosen = preset_for(file, preset) or (packaged.preset if packaged else None)
    if chosen is None:
        raise ConfigError(f"weights {name!r}: say which projection preset they were trained "
                          "with (--preset)")  # fmt: skip
    check_preset(chosen)
    entry = NamedWeights(
        name=name,
        file=packaged.file if packaged else f"{name}.pth.tar",
        sha256=digest,
        source=(packaged.source if packaged else "") or source or str(file.resolve()),
        preset=chosen,
    )
    folder = weights_dir()
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_file(folder / entry.file) as out, file.open("rb") as src:
        shutil.copyfileobj(src, out)
    registry = _added()
    registry[name] = asdict(entry)
    write_text_atomic(_registry_path(), json.dumps(registry, indent=1, sort_keys=True))
    return entry

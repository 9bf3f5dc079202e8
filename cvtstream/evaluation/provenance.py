"""Where a report's numbers come from: the model (its weights, projection and backend, from the
index's part metadata), the cvtstream version, the command, the folders and the date.

A number means nothing without its model: a randomly initialised CVTNet gives recalls that look
like results, so every report (md, html, json) opens with this header, and says so in words
when a model was never trained.
"""

from __future__ import annotations

import html
import re
import shlex
import sys
from collections.abc import Iterable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar

from cvtstream.evaluation.types import Distinct, ModelProvenance, Provenance
from cvtstream.store.parquet import part_metadata

__all__ = ["html_lines", "markdown_lines", "model_cells", "of_run", "random_warnings"]

HANDCRAFTED = "none (handcrafted)"
_COLUMNS = ("model", "descriptor", "weights", "sha256", "projection", "backend", "index",
            "matches")  # fmt: skip


T = TypeVar("T")


def _distinct(values: Iterable[T]) -> Distinct[T]:
    """One value where every part agrees, else each distinct one (in first-seen order)."""
    seen: list[T] = []
    for v in values:
        if v not in seen:
            seen.append(v)
    return seen[0] if len(seen) == 1 else seen or None


def _weights_label(desc: Mapping[str, Any]) -> str:
    if desc.get("random_init"):
        return f"random, seed {desc.get('random_seed')}"
    if desc.get("weights") or desc.get("weights_sha256"):
        return Path(desc["weights"]).name if desc.get("weights") else "(file name not recorded)"
    name = str(desc.get("model"))
    if name.startswith("scancontext"):
        return HANDCRAFTED
    return f"not recorded (descriptors of model {name!r}, made outside cvtstream)"


def _projection_label(projection: Mapping[str, Any]) -> str:
    if projection.get("preset"):
        return str(projection["preset"])
    if isinstance(projection.get("scan_context"), dict):
        settings = projection["scan_context"]
        return "Scan Context: " + ", ".join(f"{k} {v}" for k, v in settings.items())
    return "not recorded"


def _model(index_dir: Path) -> ModelProvenance:
    """The model of an index, from every part's metadata (they may have been written by
    several runs: the same weights and projection, perhaps another backend)."""
    from cvtstream.store.index_dir import IndexDir

    metas = [part_metadata(p) for parts in IndexDir(index_dir).sessions().values() for p in parts]
    descs = [m.get("descriptor") or {} for m in metas]
    projections = [m.get("projection") or {} for m in metas]
    desc = descs[0] if descs else {}
    name = str(desc.get("model", "unknown"))
    backend = _distinct(d.get("backend") for d in descs)
    if backend is None and name.startswith("scancontext"):
        backend = "numpy"
    return ModelProvenance(
        name=name,
        weights=_distinct(_weights_label(d) for d in descs),
        weights_sha256=_distinct(d.get("weights_sha256") for d in descs),
        weights_path=_distinct(d.get("weights") for d in descs),
        random_init=_distinct(d.get("random_init") for d in descs),
        random_seed=_distinct(d.get("random_seed") for d in descs),
        projection=_distinct(_projection_label(p) for p in projections),
        projection_config=projections[0] if projections else None,
        backend=backend,
        precision=_distinct(d.get("precision") for d in descs),
        descriptors_by=_distinct(m.get("tool_version") for m in metas),
    )


def default_command() -> str:
    """The process's own command line, for a report made from the Python API."""
    return "python " + shlex.join(sys.argv) if sys.argv and sys.argv[0] else "python"


def of_run(index_dir: str | Path, matches_dir: str | Path, command: str | None) -> Provenance:
    """The provenance of one model's report."""
    from cvtstream import __version__

    return Provenance(
        cvtstream_version=__version__,
        command=command or default_command(),
        created_utc=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        index=str(Path(index_dir).resolve()),
        matches=str(Path(matches_dir).resolve()),
        model=_model(Path(index_dir)),
    )


def _text(value: object) -> str:
    if value is None:
        return "–"
    return ", ".join(map(str, value)) if isinstance(value, list) else str(value)


def model_cells(name: str, prov: Provenance) -> dict[str, str]:
    """The header's row for one model, column by column (md and html alike)."""
    m = prov.model
    backend = _text(m.backend) + (f" ({_text(m.precision)})" if m.precision else "")
    weights = _text(m.weights) + (" (untrained)" if m.random_init is True else "")
    cells = [name, m.name, weights, _text(m.weights_sha256), _text(m.projection), backend,
             prov.index, prov.matches]  # fmt: skip
    return dict(zip(_COLUMNS, cells, strict=True))


def random_warnings(provs: Mapping[str, Provenance]) -> list[str]:
    """One sentence per randomly initialised model: numbers that must not be mistaken."""
    return [
        f"{name} is a RANDOMLY INITIALISED (untrained) model ({_text(p.model.weights)}): "
        "its descriptors mean nothing for place recognition, and neither do its numbers."
        for name, p in provs.items()
        if p.model.random_init
    ]


def _made(provs: Mapping[str, Provenance]) -> str:
    """Version, command and date in one sentence; what the models differ in is each listed."""
    version, command, date = (
        [str(v) for v in dict.fromkeys(getattr(p, k) for p in provs.values())]
        for k in ("cvtstream_version", "command", "created_utc")
    )
    return (f"Made by cvtstream {', '.join(version)} with `{'`; `'.join(command)}` on "
            f"{', '.join(date)} (UTC).")  # fmt: skip


def markdown_lines(provs: Mapping[str, Provenance]) -> list[str]:
    """The report.md header of these models' reports: any random model first, how they were
    made, a row per model."""
    lines = ["## Provenance", ""]
    lines += [f"> **Warning: {w}**\n" for w in random_warnings(provs)]
    lines += [_made(provs), "", "| " + " | ".join(_COLUMNS) + " |", "|---" * len(_COLUMNS) + "|"]
    for name, prov in provs.items():
        cells = model_cells(name, prov)
        cells["index"], cells["matches"] = f"`{cells['index']}`", f"`{cells['matches']}`"
        lines.append("| " + " | ".join(cells.values()) + " |")
    return [*lines, ""]


def html_lines(provs: Mapping[str, Provenance]) -> list[str]:
    """The report.html header, as :func:`markdown_lines`."""
    esc = html.escape
    made = esc(_made(provs))
    made = re.sub(r"`([^`]*)`", r"<code>\1</code>", made)
    out = [
        "<section id='provenance'><h2>Provenance</h2>",
        *(f"<p class='warning'><b>Warning: {esc(w)}</b></p>" for w in random_warnings(provs)),
        f"<p class='note'>{made}</p>",
        "<table><tr>" + "".join(f"<th>{c}</th>" for c in _COLUMNS) + "</tr>",
    ]
    for name, prov in provs.items():
        cells = model_cells(name, prov)
        out.append("<tr>" + "".join(f"<td>{esc(v)}</td>" for v in cells.values()) + "</tr>")
    return [*out, "</table></section>"]

"""Engines move work through workers: ``local`` (this machine's processes) and ``ray`` (a Ray
cluster). Each offers the same two operations (:class:`Engine`): index units (each worker runs
:func:`cvtstream.indexing.worker.embed_unit`) and match query sessions (each worker searches
and verifies them, :class:`SessionMatcher`); both hand every result back to one writer in this
process, so every engine produces the same tables.
"""

from __future__ import annotations

from collections.abc import Callable

from cvtstream.engine.base import Engine, EngineKind, EngineSettings, SessionMatcher, UnitFailure
from cvtstream.engine.local import LocalEngine
from cvtstream.engine.ray import RayEngine

__all__ = [
    "ENGINES",
    "Engine",
    "EngineSettings",
    "SessionMatcher",
    "UnitFailure",
    "engine_for",
]

ENGINES: dict[EngineKind, Callable[[EngineSettings], Engine]] = {
    "local": LocalEngine,
    "ray": RayEngine,
}


def engine_for(settings: EngineSettings) -> Engine:
    """The engine ``settings.kind`` names, set up with ``settings``."""
    return ENGINES[settings.kind](settings)

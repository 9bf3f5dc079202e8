"""Engines move units of indexing work through workers: ``local`` (this machine's processes)
and ``ray`` (a Ray cluster). Both run :func:`cvtstream.indexing.worker.embed_unit` and hand
each unit's rows back to one writer, so both produce the same table."""

from cvtstream.engine.local import run_local

__all__ = ["run_local"]

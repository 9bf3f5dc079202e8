"""Engines move work through workers: ``local`` (this machine's processes) and ``ray`` (a Ray
cluster). Indexing units run :func:`cvtstream.indexing.worker.embed_unit`, matching runs
:func:`cvtstream.retrieval.run_task` per query session; both hand each result back to one
writer, so every engine produces the same tables."""

from cvtstream.engine.local import run_local

__all__ = ["run_local"]

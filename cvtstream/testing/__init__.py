"""Aids for the tests and the benchmarks, imported by neither the tool nor its library: logs
damaged on purpose (:mod:`.damage`) and the per-query search that the batched one must equal
(:mod:`.per_query_search`)."""

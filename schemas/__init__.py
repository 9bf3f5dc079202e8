"""Versioned table schemas, as data files; installed as ``cvtstream.schemas`` (pyproject maps it)."""

"""Indexing work: units planned from logs (plan) and the work of one unit (worker)."""

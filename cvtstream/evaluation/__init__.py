"""Evaluation: place-recognition metrics from matches and poses, and the reports built on them."""

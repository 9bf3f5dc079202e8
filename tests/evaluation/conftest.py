"""CVTNet indexes of the small fleet, made on the command line as a user makes them: one with a
randomly initialised model, one with the reference checkpoint, each with its matches."""

from __future__ import annotations

from pathlib import Path

import pytest

from cvtstream.retrieval import search, write_matches
from tests.conftest import built_once, run_cli

# The index options that ask for a randomly initialised CVTNet (it must be asked for by name).
RANDOM_CVTNET: list[str] = ["--weights", "random"]
LOGS = ("00-base.mcap", "01-reverse.mcap")


def index_cvtnet(fleet: Path, out: Path, weights: list[str]) -> None:
    """``cvtstream index`` of two of the small fleet's sessions with CVTNet and ``weights``
    (options), then 01-reverse matched against 00-base; returns the matches folder."""
    run = ["index", *(str(fleet / log) for log in LOGS),
           "--out", str(out / "idx"), "--descriptor", "cvtnet", "--precision", "fp32",
           "--workers", "1", *weights]  # fmt: skip
    done = run_cli(*run)
    assert done.returncode == 0, done.stderr
    found = search(out / "idx", queries=["01-reverse"], db=["00-base"], top_k=5)
    write_matches(out / "m", found, {})


@pytest.fixture(scope="session")
def random_run(tmp_path_factory: pytest.TempPathFactory, small_fleet: Path) -> tuple[Path, Path]:
    """(index, matches) of a randomly initialised CVTNet (read-only)."""
    root = built_once(tmp_path_factory, "random_run", lambda out: index_cvtnet(
        small_fleet, out, [*RANDOM_CVTNET, "--preset", "vlp16"]), copy=True)  # fmt: skip
    return root / "idx", root / "m"


@pytest.fixture(scope="session")
def trained_run(
    tmp_path_factory: pytest.TempPathFactory, small_fleet: Path, reference_weights: Path
) -> tuple[Path, Path]:
    """(index, matches) of the reference checkpoint, with its own projection (read-only)."""
    root = built_once(tmp_path_factory, "trained_run", lambda out: index_cvtnet(
        small_fleet, out, ["--weights", str(reference_weights)]), copy=True)  # fmt: skip
    return root / "idx", root / "m"

"""Commands import only what they run: matching, reporting, the pose graph, the Foxglove view,
inspecting logs and reading a pipeline definition never load torch (seconds of start-up on two
cores); the trainer, which needs it, does."""

from __future__ import annotations

import subprocess
import sys

import pytest

#: what the command line's match, report, posegraph, foxglove and inspect commands import
TORCH_FREE = [
    "cvtstream.cli",
    "from cvtstream.pipeline import EngineSettings, MatchStage, match_index",
    "from cvtstream.pipeline import ReportStage, report_models",
    "cvtstream.posegraph",
    "cvtstream.visualization",
    "cvtstream.sources.inspection",
    "cvtstream.sources.scans",
    "cvtstream.api",
    "from cvtstream.pipeline import load_pipeline, run_pipeline",
]


def _loads_torch(statement: str) -> bool:
    code = statement if statement.startswith("from ") else f"import {statement}"
    probe = f"import sys; {code}; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return out.stdout.strip().splitlines()[-1] == "True"


@pytest.mark.parametrize("statement", TORCH_FREE)
def test_commands_that_do_not_embed_never_import_torch(statement: str) -> None:
    assert not _loads_torch(statement), f"{statement} imports torch"


def test_the_trainer_loads_torch_so_the_probe_sees_it() -> None:
    assert _loads_torch("cvtstream.training.trainer")

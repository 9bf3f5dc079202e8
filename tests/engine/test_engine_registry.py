"""The engine registry: one engine per kind the settings accept, and the index and match jobs
run on the one it gives."""

from __future__ import annotations

from pathlib import Path
from typing import Any, get_args

import pytest

from cvtstream.engine import ENGINES
from cvtstream.engine.base import EngineKind
from cvtstream.engine.local import LocalEngine
from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import MatchStage, index_logs, match_index


def test_every_kind_the_settings_accept_has_its_engine() -> None:
    assert set(ENGINES) == set(get_args(EngineKind))


def test_the_jobs_run_on_the_engine_the_registry_gives(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, small_fleet: Path
) -> None:
    heard: list[str] = []

    class Heard(LocalEngine):
        def index(self, *args: Any, **kwargs: Any) -> None:
            heard.append("index")
            super().index(*args, **kwargs)

        def match(self, *args: Any, **kwargs: Any) -> set[str]:
            heard.append("match")
            return super().match(*args, **kwargs)

    monkeypatch.setitem(ENGINES, "local", Heard)
    logs = [small_fleet / "00-base.mcap", small_fleet / "01-reverse.mcap"]
    assert index_logs(logs, tmp_path / "idx", IndexSpec(descriptor="scancontext")).exit_code == 0
    stage = MatchStage(out=tmp_path / "m", queries=["01-reverse"], db=["00-base"], top_k=2)
    assert match_index(tmp_path / "idx", stage).rows == 30 * 2
    assert heard == ["index", "match"]

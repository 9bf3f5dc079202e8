"""The match job: every query session's matches, streamed to Parquet, here or on a Ray cluster.

What ``cvtstream match`` and a pipeline's ``match:`` stage run. The search index is brought up
to date first; then each query session is searched on its own (locally, or by actors spread
over a Ray cluster's nodes) and its part written whole by this process as it comes back, so
memory holds a query session's matches (and the one before, while its part is written).
Resumable: a query session whose part was made with the same settings from the same search
index is not searched again, so a run that was killed and run again ends with exactly a clean
run's output. ``OUT/match.json`` records the run: settings, method, and the recall of the
compressed index against exact search.

With ``verify``, each query session's candidates are then registered against their database
scans, read back from the logs (:mod:`cvtstream.verification`), before its part is written:
locally in a pool of worker processes, or on the Ray actor that searched it.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, model_validator

from cvtstream.atomic import output_error, write_text_atomic
from cvtstream.engine import EngineSettings, engine_for
from cvtstream.errors import ConfigError, CvtstreamError
from cvtstream.retrieval import (
    MatchSettings,
    Prepared,
    QueryTask,
    RecallSample,
    TaskResult,
    part_path,
    prepare,
    write_part,
)
from cvtstream.retrieval.matches import HIVE_PREFIX
from cvtstream.store.index_dir import IndexDir, plain_partitions
from cvtstream.store.parquet import part_metadata
from cvtstream.verification import VerifySettings
from cvtstream.verification.verify import require_logs

__all__ = ["MatchEvents", "MatchResult", "MatchStage", "match_index"]


class MatchStage(MatchSettings):
    """A match run: what to match (:class:`MatchSettings`), where to write it, on what engine."""

    what: ClassVar[str] = "match stage"

    out: Path
    engine: EngineSettings = EngineSettings()
    overwrite: bool = Field(
        default=False, description="replace parts that other match settings wrote into out"
    )
    verify: VerifySettings | None = Field(
        default=None, description="register each query's best candidates (matches v2 columns)"
    )

    @model_validator(mode="after")
    def _verified_ranks_have_a_yaw(self) -> MatchStage:
        if self.verify is not None and self.verify.init == "yaw" and self.yaw_top < 1:
            raise ValueError("verify starts from the estimated yaw: yaw_top must be at least 1 "
                             "(or verify.init: prior)")  # fmt: skip
        return self


def verify_metadata(settings: VerifySettings) -> dict[str, Any]:
    """What a verified part records of how it was verified."""
    import importlib.metadata

    return {**settings.model_dump(mode="json", exclude={"logs"}), "library": "small_gicp",
            "library_version": importlib.metadata.version("small_gicp")}  # fmt: skip


@dataclass(frozen=True)
class MatchEvents:
    """Progress: ``part(result)`` after each query session's part is written,
    ``verified(candidates)`` after each verified batch."""

    part: Callable[[TaskResult], None] | None = None
    verified: Callable[[int], None] | None = None


@dataclass
class MatchResult:
    """What a match run did; ``summary()`` is what ``match --json`` ends with."""

    out: Path
    method: str
    queries: list[QueryTask]
    searched: int = 0
    already_done: int = 0
    rows: int = 0
    recall: dict[str, Any] = field(default_factory=dict)
    nodes: set[str] = field(default_factory=set)
    seconds: float = 0.0

    def summary(self) -> dict[str, Any]:
        return {"out": str(self.out), "method": self.method, "queries": len(self.queries),
                "searched": self.searched, "already_done": self.already_done, "rows": self.rows,
                "recall": self.recall, "nodes": sorted(self.nodes),
                "seconds": round(self.seconds, 3)}  # fmt: skip


def _task_settings(run: Prepared, task: QueryTask) -> dict[str, Any]:
    """What a query session's part answers: its databases and the match settings."""
    settings = run.settings.model_dump(mode="json", exclude={"queries", "db"})
    kept = {k: v for k, v in settings.items() if k not in ("out", "engine", "overwrite")}
    if kept.get("verify") is None:  # parts from before verification existed stay comparable
        kept.pop("verify", None)
    else:  # where the logs are read from does not change what is found
        kept["verify"].pop("logs", None)
    if not run.fleet.retrieval:  # nor do the re-ranking settings matter to plain L2 search
        kept.pop("rerank", None)
    return {**kept, "query": task.query, "db": list(task.dbs)}


def _run_key(run: Prepared, task: QueryTask) -> str:
    """Everything a query session's part depends on, hashed: its settings and the index."""
    catalog = run.fleet.catalog
    basis = {
        "task": _task_settings(run, task),
        "method": run.method,
        "index": [
            catalog["generation"],
            catalog["rows"],
            catalog["sessions"],
            (catalog.get("ivfpq") or {}).get("file"),
        ],
        "sample": len(run.sample.get(task.query, ())),
    }
    return hashlib.sha256(json.dumps(basis, sort_keys=True).encode()).hexdigest()[:16]


def _part_meta(out: Path, task: QueryTask) -> dict[str, Any] | None:
    path = part_path(out, task.query)
    if not path.is_file():
        return None
    try:
        return part_metadata(path)
    except (CvtstreamError, OSError, ValueError):
        return None


def _finished(meta: dict[str, Any] | None, key: str) -> RecallSample | None:
    """The recall counts of a part this run would write again, or None."""
    if meta is None or meta.get("run_key") != key:
        return None
    return RecallSample(**meta.get("search", {}).get("recall_counts", {}))


def _changes(then: dict[str, Any], now: dict[str, Any], prefix: str = "") -> list[str]:
    """What differs, field by field where both sides hold nested settings (so a change
    names the one field that changed, and a section added or removed is named once)."""
    out = []
    for key in sorted(then.keys() | now.keys()):
        a, b = then.get(key), now.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _changes(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} then, {b!r} now")
    return out


def _refuse_other_settings(out: Path, task: QueryTask, meta: dict[str, Any] | None,
                           now: dict[str, Any]) -> None:  # fmt: skip
    """A part another run's settings wrote is that run's result: replaced only when asked.
    (A part from the same settings and an older index is simply brought up to date.)"""
    before = (meta or {}).get("task_settings")
    if before is None or before == now:
        return
    what = "; ".join(_changes(before, now))
    raise ConfigError(
        f"{out}: already holds matches of query session {task.query} made with other settings "
        f"({what}); use another --out, or --overwrite to replace them"
    )


def match_index(
    index_dir: str | Path,
    stage: MatchStage,
    events: MatchEvents | None = None,
) -> MatchResult:
    """Match ``stage``'s query sessions of ``index_dir`` into ``stage.out``."""
    events = events or MatchEvents()
    clock = time.perf_counter()
    root = Path(index_dir)
    run = prepare(root, stage)
    if stage.verify is not None:
        require_logs(root, list(dict.fromkeys(n for t in run.tasks for n in (t.query, *t.dbs))),
                     stage.verify.logs)  # fmt: skip
    out = Path(stage.out)
    try:
        plain_partitions(out / "matches", HIVE_PREFIX)  # an earlier layout's folders
    except OSError as exc:
        raise output_error(out / "matches", exc) from exc
    for stale in (out / "matches").glob("*/.*.tmp"):  # what a kill left
        stale.unlink(missing_ok=True)
    result = MatchResult(out=out, method=run.method, queries=run.tasks)
    index_meta = {"path": str(root), "identity": IndexDir(root).identity()}
    recall = RecallSample()
    keys = {t.query: _run_key(run, t) for t in run.tasks}
    metas = {t.query: _part_meta(out, t) for t in run.tasks}
    if not stage.overwrite:  # checked before anything is written
        for task in run.tasks:
            _refuse_other_settings(out, task, metas[task.query], _task_settings(run, task))
    todo = []
    for task in run.tasks:
        done = _finished(metas[task.query], keys[task.query])
        if done is None:
            todo.append(task)
        else:
            recall.merge(done)
            result.already_done += 1

    def write(done: TaskResult) -> None:
        meta = run.metadata(done.task, done.recall)
        if stage.verify is not None:
            meta["verify"] = verify_metadata(stage.verify)
        meta["search"]["recall_counts"] = vars(done.recall)
        meta.update(index=index_meta, run_key=keys[done.task.query],
                    task_settings=_task_settings(run, done.task))  # fmt: skip
        write_part(out, done.task.query, done.table, meta)
        recall.merge(done.recall)
        result.searched += 1
        result.rows += done.table.num_rows
        if events.part is not None:
            events.part(done)

    result.nodes = engine_for(stage.engine).match(run, todo, stage.verify, on_result=write,
                                                  on_verified=events.verified)  # fmt: skip
    result.recall = recall.as_dict() if run.method != "exact" else {}
    summary = {
        "settings": stage.model_dump(mode="json", exclude={"out", "engine", "overwrite"}),
        "method": run.method,
        "index": index_meta,
        "search_index": {
            "rows": run.fleet.size,
            "sessions": len(run.fleet.sessions),
            "ivfpq": run.fleet.catalog.get("ivfpq"),
        },
        "queries": [t.query for t in run.tasks],
        "recall": result.recall,
        "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "match.json", json.dumps(summary, indent=1))
    result.seconds = time.perf_counter() - clock
    return result

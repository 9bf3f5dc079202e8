"""The index job: logs into a descriptor table, resumably, on the local or Ray engine.

``index_logs`` is what ``cvtstream index`` runs: plan units, skip what the manifest says is
done, run the rest on an engine, write each unit's part file and then its manifest entry.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pyarrow as pa

from cvtstream.engine import EngineSettings, engine_for
from cvtstream.errors import ConfigError, SourceError
from cvtstream.indexing.plan import DEFAULT_SPLIT_BYTES, Unit, plan_units
from cvtstream.indexing.spec import IndexSpec
from cvtstream.indexing.worker import DescriptorJob, UnitOutput
from cvtstream.sources.read_report import LogReport, ReadReport
from cvtstream.store.index_dir import IndexDir, check_session
from cvtstream.store.logs import record_location, resolve_log
from cvtstream.store.parquet import PartWriter

__all__ = ["EngineSettings", "IndexEvents", "IndexResult", "check_session", "index_logs"]

ROW_GROUP = 4096


@dataclass
class IndexEvents:
    """What a caller (the CLI's progress bar) hears of a run; every hook is optional."""

    planned: Callable[[int, int, int], None] | None = None  # units to do, done, scans to do
    advance: Callable[[int], None] | None = None  # scans embedded
    unit_done: Callable[[Unit, dict[str, Any]], None] | None = None
    preset_chosen: Callable[[str], None] | None = None  # what preset "auto" chose, and why


@dataclass
class IndexResult:
    """What a run did and what it found; ``exit_code`` is 0 only when every input indexed."""

    out: Path
    units: int = 0
    already_done: int = 0
    indexed: int = 0
    rows_written: int = 0
    seconds: float = 0.0
    failed: list[str] = field(default_factory=list)
    empty: list[str] = field(default_factory=list)
    logs: dict[str, ReadReport] = field(default_factory=dict)  # by log

    @property
    def damaged(self) -> list[str]:
        return [f"{log}: {d}" for log, read in self.logs.items() for d in read.damage]

    @property
    def scans(self) -> int:
        return sum(read.scans for read in self.logs.values())

    @property
    def exit_code(self) -> int:
        return 1 if self.failed or self.damaged else 0

    def summary(self) -> dict[str, Any]:
        """What ``index --json`` ends with: the run's counts and every log's."""
        return {
            "out": str(self.out), "units": self.units, "indexed": self.indexed,
            "already_done": self.already_done, "rows_written": self.rows_written,
            "scans": self.scans, "seconds": round(self.seconds, 3), "failed": self.failed,
            "damaged": self.damaged, "empty": self.empty, "exit_code": self.exit_code,
            "logs": [{"log": log, **read.summary()} for log, read in self.logs.items()],
        }  # fmt: skip


def _is_done(index: IndexDir, unit: Unit) -> bool:
    entry = index.done(unit.id)
    if entry is None or entry.get("unit", {}).get("fingerprint") != unit.fingerprint:
        return False
    part = entry.get("part")
    return part is None or index.recorded_part(part).exists()


def _recorded_path(index: IndexDir, meta: dict[str, Any]) -> str | None:
    """The real path of the log a manifest entry names (stored relative by this version,
    absolute by earlier ones); None when it is not found."""
    try:
        return os.path.realpath(resolve_log(str(meta["log"]), index.root))
    except (KeyError, SourceError):
        return None


def _adopt(index: IndexDir, units: list[Unit]) -> list[Unit]:
    """Units already done under another name of the same log (an index written when logs
    were stored by absolute path, or from another folder) keep that entry's id and ``log``,
    so a re-run skips them instead of indexing the log again beside its old rows."""
    done: dict[tuple[Any, ...], dict[str, Any]] = {}
    for entry in index.entries():
        meta = entry.get("unit", {})
        where = _recorded_path(index, meta)
        if where is not None:
            done[(where, meta.get("topic"), meta.get("start_ns"), meta.get("end_ns"))] = meta
    out = []
    for unit in units:
        meta = done.get((unit.path, unit.topic, unit.start_ns, unit.end_ns))
        if meta and meta.get("id") != unit.id and meta.get("fingerprint") == unit.fingerprint:
            unit = replace(unit, id=str(meta["id"]), log=str(meta["log"]))
        out.append(unit)
    return out


def _reconcile(index: IndexDir, units: list[Unit]) -> None:
    """Drop parts of logs that changed, or were cut into other units, since they were indexed:
    otherwise their old rows would sit beside the new ones. Logs are compared by where they
    are, whatever path the entry stores; an entry whose log is not where it says, with the
    fingerprint of a planned unit, is that log moved: dropped, so it is indexed again under
    its path now rather than twice."""
    planned: dict[str, dict[str, str]] = {}
    for unit in units:
        planned.setdefault(unit.path, {})[unit.id] = unit.fingerprint
    moved = {(u.fingerprint, u.topic, u.start_ns, u.end_ns) for u in units}
    for entry in index.entries():
        meta = entry.get("unit", {})
        where = _recorded_path(index, meta)
        ids: dict[str, str] | None
        if where is None:  # its log is gone from where the entry says: moved, if planned now
            work = (meta.get("fingerprint"), meta.get("topic"), meta.get("start_ns"),
                    meta.get("end_ns"))  # fmt: skip
            ids = {} if work in moved else None
        else:
            ids = planned.get(where)
        if ids is None or ids.get(meta.get("id")) == meta.get("fingerprint"):
            continue
        if entry.get("part"):
            index.recorded_part(entry["part"]).unlink(missing_ok=True)  # the part, then entry
        (index.manifest / f"{meta.get('id')}.json").unlink(missing_ok=True)


def _choose_preset(out: Path, units: list[Unit], events: IndexEvents) -> str:
    """``preset: auto``: the preset of the index being resumed, else the one that fits the
    first scans of the first log (one index holds one projection)."""
    from cvtstream.projection import guess_log_preset

    made = ((IndexDir(out).identity() or {}).get("projection") or {}).get("preset")
    if made:
        name = str(made)
        note = f"preset auto: {name}, as the index in {out} was made"
    else:
        if not units:
            raise ConfigError("preset auto: no log with point clouds to tell the sensor by")
        first = units[0]
        guess = guess_log_preset(first.path, first.topic)
        name, note = guess.name, f"{guess.note}, from {guess.scans} scans of {first.path}"
    if events.preset_chosen is not None:
        events.preset_chosen(note)
    return name


def index_logs(
    sources: Iterable[str | Path],
    out: str | Path,
    spec: IndexSpec | None = None,
    *,
    topic: str | None = None,
    session: str | None = None,
    engine: EngineSettings | None = None,
    split_bytes: int = DEFAULT_SPLIT_BYTES,
    events: IndexEvents | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> IndexResult:
    """Index every point cloud of ``sources`` into the descriptor table at ``out``.

    ``start_ns``/``end_ns`` keep the scans of that log time only; the index then holds each
    log's scans of the last window asked for (as a log cut into other units does).

    The table and manifest store each log's path relative to ``out`` where they can (see
    :mod:`cvtstream.store.logs`). Re-runs skip what is done (same unit, same input
    fingerprint; indexes that stored absolute paths included); a run killed at any moment
    and run again ends with exactly the rows of a clean run. Logs that cannot be read, or are
    damaged, are listed in the result and the rest is indexed.
    """
    clock = time.perf_counter()
    runner = engine_for(engine or EngineSettings())
    spec = runner.fit(spec or IndexSpec())
    spec.check_weights()  # before any work: a random CVTNet only when asked for
    events = events or IndexEvents()
    if session is not None:
        check_session(session)
    plan = plan_units(sources, topic=topic, session=session, split_bytes=split_bytes,
                      start_ns=start_ns, end_ns=end_ns, index_dir=out)  # fmt: skip
    for unit in plan.units:
        check_session(unit.session)
    result = IndexResult(out=Path(out), failed=list(plan.failed), empty=list(plan.empty))
    result.units = len(plan.units)
    if spec.preset == "auto":
        spec = spec.model_copy(update={"preset": _choose_preset(Path(out), plan.units, events)})
    with IndexDir(out) as index:
        job = DescriptorJob.load(spec)  # the identity needs the model (weights hash, ...)
        index.claim(job.identity())
        record_location(index.root)
        plan.units = _adopt(index, plan.units)
        _reconcile(index, plan.units)
        todo = [u for u in plan.units if not _is_done(index, u)]
        result.already_done = len(plan.units) - len(todo)
        metadata = job.metadata()
        schema = job.schema
        local_job = job if runner.in_process else None  # workers load their own; free this one
        del job
        if events.planned is not None:
            events.planned(len(todo), result.already_done, sum(u.expected_scans or 0 for u in todo))

        def write(output: UnitOutput) -> None:
            unit = output.unit
            part = None
            if output.table.num_rows:
                path = index.part_path(unit.session, unit.id)
                with PartWriter(path, schema, {**metadata, "unit": unit.record()}) as writer:
                    # One row group per ROW_GROUP rows, not per model batch: readers prune by
                    # row-group statistics, which 8-row groups make useless.
                    rows = output.table.combine_chunks()
                    for batch in rows.to_batches(max_chunksize=ROW_GROUP):
                        writer.write(pa.Table.from_batches([batch]))
                part = str(path.relative_to(index.root))
            entry = {
                "unit": unit.record(),
                "rows": output.table.num_rows,
                "part": part,
                "report": output.report.record(),
                "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            }
            index.finish(unit.id, entry)
            result.indexed += 1
            result.rows_written += output.table.num_rows
            if events.unit_done is not None:
                events.unit_done(unit, entry)

        def fail(unit: Unit, reason: str) -> None:
            result.failed.append(reason)

        runner.index(todo, spec, on_output=write, on_failure=fail, progress=events.advance,
                     job=local_job)  # fmt: skip
        planned = {u.id: u.path for u in plan.units}  # reported by where each log is read
        for entry in index.entries():
            meta = entry.get("unit", {})
            if meta.get("id") not in planned:
                continue
            log = planned[meta["id"]]
            report = LogReport.from_record(
                entry.get("report") or {}, path=log, session=meta["session"]
            )
            result.logs.setdefault(log, ReadReport()).logs.append(report)
            if report.error:
                result.failed.append(f"{log}: {report.error}")
    result.seconds = time.perf_counter() - clock
    return result

"""The Ray engine: the same work on a Ray cluster, for when one machine is not enough.

Indexing:

Units become a dataset (one row each, one block each, so they spread over the cluster);
``map_batches`` runs them on an actor pool of :class:`_UnitIndexer` (each actor loads the model
once) and returns pyarrow tables, so the descriptor column stays ``fixed_size_list`` all the
way; the driver writes them, one writer, as the local engine does. The pool is sized to leave
a CPU free for Ray's read tasks (an actor pool that takes every CPU hangs: ray#44687).

Matching: query sessions go to a pool of :class:`_QueryMatcher` actors spread over the nodes;
each opens the memory-mapped search index once and returns each query session's matches
table; the driver writes them. The index folder must be one every node can reach (the driver
writes, workers read logs and the search index).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.compute as pc

from cvtstream.engine.base import (
    EngineSettings,
    OnFailure,
    OnOutput,
    OnResult,
    SessionMatcher,
    UnitFailure,
    run_unit,
)
from cvtstream.errors import ConfigError
from cvtstream.indexing.plan import Unit
from cvtstream.indexing.spec import IndexSpec
from cvtstream.indexing.worker import DescriptorJob, UnitOutput
from cvtstream.sources.read_report import LogReport
from cvtstream.store.schema import table_schema

if TYPE_CHECKING:
    from cvtstream.retrieval import Prepared, QueryTask, TaskResult
    from cvtstream.verification import VerifySettings

__all__ = ["RayEngine"]

_UNIT = "_unit"
_INFO = "_info"  # JSON on the first row of each unit: the report, the row count or the failure


class _UnitIndexer:
    """A Ray actor: holds one model, indexes one unit per call."""

    def __init__(self, spec: dict[str, Any]) -> None:
        self.job = DescriptorJob.load(IndexSpec(**spec))

    def __call__(self, batch: pa.Table) -> pa.Table:
        outs = []
        for row in batch.to_pylist():
            unit = Unit(**json.loads(row["unit"]))
            try:
                out = run_unit(unit, self.job, None)
            except UnitFailure as exc:
                outs.append(_marker(unit, {"failure": str(exc)}, self.job))
                continue
            info = {"report": out.report.record(), "rows": out.table.num_rows}
            outs.append(_marker(unit, info, self.job))
            if out.table.num_rows:
                outs.append(_tag(out.table, unit, None))
        return pa.concat_tables(outs)


def _tag(table: pa.Table, unit: Unit, info: dict[str, Any] | None) -> pa.Table:
    n = table.num_rows
    table = table.append_column(_UNIT, pa.array([unit.id] * n, pa.string()))
    first = [json.dumps({"unit": unit.as_dict(), **info})] if info is not None else []
    return table.append_column(_INFO, pa.array(first + [None] * (n - len(first)), pa.string()))


def _marker(unit: Unit, info: dict[str, Any], job: DescriptorJob) -> pa.Table:
    """A one-row table carrying a unit's report (its ``seq`` is -1; the driver drops it)."""
    schema = job.schema
    row: dict[str, Any] = {f.name: [None] for f in schema}
    row.update(session=[unit.session], log=[unit.log], topic=[unit.topic or ""], seq=[-1],
               stamp_ns=[0], log_time_ns=[0], frame_id=[""], num_points=[0])  # fmt: skip
    row["descriptor"] = pa.FixedSizeListArray.from_arrays(
        pa.array([0.0] * job.model.dim, pa.float32()), job.model.dim
    )
    width = schema.field("yaw_signature").type.list_size
    row["yaw_signature"] = pa.FixedSizeListArray.from_arrays(
        pa.array([0] * width, pa.uint8()), width
    )
    return _tag(pa.Table.from_pydict(row, schema=schema), unit, info)


class RayEngine:
    """A Ray cluster: the one at ``address``, or a local one of ``num_cpus`` CPUs."""

    def __init__(self, settings: EngineSettings) -> None:
        self.settings = settings

    @property
    def in_process(self) -> bool:
        return False

    def fit(self, spec: IndexSpec) -> IndexSpec:
        """Unchanged: each actor's threads come from the cluster's CPUs, once it is up."""
        return spec

    def index(
        self,
        units: Iterable[Unit],
        spec: IndexSpec,
        *,
        on_output: OnOutput,
        on_failure: OnFailure,
        progress: Callable[[int], None] | None = None,
        job: DescriptorJob | None = None,
    ) -> None:
        todo = list(units)
        if not todo:
            return
        with _cluster(self.settings):
            import ray
            import ray.data

            cpus = int(ray.cluster_resources().get("CPU", 1))
            workers = self.settings.workers
            pool = max(1, min(workers or cpus - 1, len(todo), max(cpus - 1, 1)))
            per_actor = max(1, (cpus - 1) // pool) if cpus > 1 else 1
            spec = spec.model_copy(update={"threads": spec.threads or per_actor})
            ctx = ray.data.DataContext.get_current()
            ctx.enable_progress_bars = False
            ctx.verbose_stats_logs = False
            items = [{"unit": json.dumps(u.as_dict())} for u in todo]
            data = ray.data.from_items(items, override_num_blocks=len(items)).map_batches(
                _UnitIndexer,
                fn_constructor_kwargs={"spec": spec.model_dump(mode="json")},
                batch_size=1,
                batch_format="pyarrow",
                concurrency=pool,
                num_cpus=per_actor,
            )
            _collect(data, on_output, on_failure, progress)

    def match(
        self,
        run: Prepared,
        tasks: Iterable[QueryTask],
        verify: VerifySettings | None,
        *,
        on_result: OnResult,
        on_verified: Callable[[int], None] | None = None,
    ) -> set[str]:
        """Query sessions on actors spread over the nodes (``on_verified`` is not heard: the
        actors verify where they searched)."""
        todo = list(tasks)
        if not todo:
            return set()
        from cvtstream.retrieval import MatchSettings

        fields = run.settings.model_dump(mode="json", include=set(MatchSettings.model_fields))
        verify_fields = verify.model_dump(mode="json") if verify is not None else None
        index_dir = str(run.fleet.index_dir)
        with _cluster(self.settings):
            import ray
            from ray.util import ActorPool

            nodes = [n for n in ray.nodes() if n.get("Alive")]  # type: ignore[no-untyped-call]
            count = max(1, min(self.settings.workers or len(nodes), len(todo)))
            actor = ray.remote(num_cpus=1, scheduling_strategy="SPREAD")(_QueryMatcher)
            pool = ActorPool([
                actor.remote(index_dir, fields, run.method, verify_fields)
                for _ in range(count)
            ])  # fmt: skip
            seen: set[str] = set()
            for result, node in pool.map_unordered(
                lambda a, t: a.run.remote(t, run.sample.get(t.query)), todo
            ):
                seen.add(node)
                on_result(result)
            return seen


def _collect(
    data: Any,
    on_output: OnOutput,
    on_failure: OnFailure,
    progress: Callable[[int], None] | None,
) -> None:
    """Reassemble each unit's rows (they may arrive in several blocks) and hand it on."""
    waiting: dict[str, tuple[Unit | None, dict[str, Any] | None, list[pa.Table]]] = {}
    for block in data.iter_batches(batch_format="pyarrow", batch_size=None):
        for unit_id in set(block.column(_UNIT).to_pylist()):
            part = block.filter(pc.equal(block.column(_UNIT), unit_id))
            unit, info, parts = waiting.get(unit_id, (None, None, []))
            for text in part.column(_INFO).to_pylist():
                if text is not None:
                    meta = json.loads(text)
                    unit, info = Unit(**meta.pop("unit")), meta
            rows = part.filter(pc.greater_equal(part.column("seq"), 0))
            if rows.num_rows:
                parts.append(rows.drop_columns([_UNIT, _INFO]))
                if progress is not None:
                    progress(rows.num_rows)
            waiting[unit_id] = (unit, info, parts)
            if unit is None or info is None:
                continue
            if "failure" in info:
                del waiting[unit_id]
                on_failure(unit, info["failure"])
            elif sum(p.num_rows for p in parts) == info["rows"]:
                del waiting[unit_id]
                table = pa.concat_tables(parts) if parts else _schema(block).empty_table()
                report = LogReport.from_record(info["report"], path=unit.path, session=unit.session)
                on_output(UnitOutput(unit, table, report))
    for unit_id, (unit, _, _) in waiting.items():
        if unit is not None:
            on_failure(unit, f"{unit.path}: the Ray engine lost part of unit {unit_id}")


def _schema(block: pa.Table) -> pa.Schema:
    """The descriptor table's schema, sized as the block's lists are."""
    size = {f: block.schema.field(f).type.list_size for f in ("descriptor", "yaw_signature")}
    return table_schema("descriptors", dim=size["descriptor"], signature=size["yaw_signature"])


@contextlib.contextmanager
def _cluster(settings: EngineSettings) -> Iterator[None]:
    """Connected to the cluster at ``address``, or a local one of ``num_cpus`` CPUs."""
    address = settings.address
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(
            "the ray engine needs Ray: pip install 'cvtstream[ray]' (or use --engine local)"
        ) from exc
    started = not ray.is_initialized()
    if started:
        ray.init(
            # No address: a cluster of its own, even where another runs on this machine (Ray
            # would join that one, and refuse the num_cpus asked for).
            address=address or "local",
            num_cpus=None if address else settings.num_cpus,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
            runtime_env={"env_vars": {"PYTHONWARNINGS": "ignore"}},
        )
    try:
        yield
    finally:
        if started:
            ray.shutdown()


class _QueryMatcher:
    """A Ray actor: opens the search index once, matches one query session per call (and
    verifies its candidates, when asked, where it searched them)."""

    def __init__(
        self, index_dir: str, settings: dict[str, Any], method: str, verify: dict[str, Any] | None
    ) -> None:
        from cvtstream.retrieval import FleetIndex, MatchSettings
        from cvtstream.verification import VerifySettings
        from cvtstream.verification.verify import Verifier

        fleet = FleetIndex.open(index_dir, update=False)
        match = MatchSettings(**settings)
        index = fleet.ivfpq(match.ivfpq) if method == "ivfpq" else None
        verifier = None if verify is None else Verifier(index_dir, VerifySettings(**verify))
        self.search = SessionMatcher(fleet, match, method, index, verifier)

    def run(self, task: QueryTask, sample: Any) -> tuple[TaskResult, str]:
        import ray

        return self.search(task, sample), ray.get_runtime_context().get_node_id()

"""The local engine: the work in this process (one worker) or in a pool of worker processes.

Indexing: each worker process loads the model once (``spawn``, so no torch state is forked)
and sets its own torch thread count. At most two units per worker are in flight: the parent
holds only their rows when they come back, never scans.

Matching: query sessions are searched here, one after another; a part is compressed and
fsynced while the next one is searched (both mostly outside the GIL), at most one part waits,
and its error surfaces here. Verification runs in a pool of ``workers`` processes.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
from collections.abc import Callable, Iterable
from concurrent.futures import (
    FIRST_COMPLETED,
    Future,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
    wait,
)
from typing import TYPE_CHECKING, Any

from cvtstream.engine.base import (
    EngineSettings,
    OnFailure,
    OnOutput,
    OnResult,
    SessionMatcher,
    UnitFailure,
    run_unit,
)
from cvtstream.hardware import usable_cpus
from cvtstream.indexing.plan import Unit
from cvtstream.indexing.spec import IndexSpec
from cvtstream.indexing.worker import DescriptorJob, UnitOutput

if TYPE_CHECKING:
    from cvtstream.retrieval import Prepared, QueryTask
    from cvtstream.verification import VerifySettings

__all__ = ["LocalEngine"]

_job: DescriptorJob | None = None
_progress: Any = None


def _init(spec: IndexSpec, progress: Any) -> None:
    global _job, _progress
    _job = DescriptorJob.load(spec)
    _progress = progress


def _work(unit: Unit) -> UnitOutput:
    assert _job is not None
    return run_unit(unit, _job, _progress.put if _progress is not None else None)


class LocalEngine:
    """This machine's processes: ``workers`` index processes (default 1: this one), and
    ``workers`` verification processes (default: one per CPU)."""

    def __init__(self, settings: EngineSettings) -> None:
        self.settings = settings

    @property
    def in_process(self) -> bool:
        return (self.settings.workers or 1) == 1

    def fit(self, spec: IndexSpec) -> IndexSpec:
        """The CPUs shared among the index workers."""
        if spec.threads is not None:
            return spec
        workers = self.settings.workers or 1
        return spec.model_copy(update={"threads": max(1, usable_cpus() // workers)})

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
        workers = self.settings.workers or 1
        if workers <= 1:
            job = job or DescriptorJob.load(spec)
            for unit in todo:
                try:
                    on_output(run_unit(unit, job, progress))
                except UnitFailure as exc:
                    on_failure(unit, str(exc))
            return
        ctx = mp.get_context("spawn")
        ticks = ctx.Queue()
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=_init, initargs=(spec, ticks)
        ) as pool:
            pending: dict[Future[UnitOutput], Unit] = {}
            feed = iter(todo)

            def top_up() -> None:
                while len(pending) < 2 * workers:
                    unit = next(feed, None)
                    if unit is None:
                        return
                    pending[pool.submit(_work, unit)] = unit

            try:
                top_up()
                while pending:
                    done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    _drain(ticks, progress)
                    for future in done:
                        unit = pending.pop(future)
                        try:
                            on_output(future.result())
                        except UnitFailure as exc:
                            on_failure(unit, str(exc))
                    top_up()
            except BaseException:  # a failed write (a full disk) or ^C: start nothing more
                pool.shutdown(wait=True, cancel_futures=True)
                raise
            _drain(ticks, progress)

    def match(
        self,
        run: Prepared,
        tasks: Iterable[QueryTask],
        verify: VerifySettings | None,
        *,
        on_result: OnResult,
        on_verified: Callable[[int], None] | None = None,
    ) -> set[str]:
        from cvtstream.verification.verify import Verifier

        workers = self.settings.workers or usable_cpus()
        with contextlib.ExitStack() as stack:
            verifier = None
            if verify is not None:
                verifier = stack.enter_context(Verifier(run.fleet.index_dir, verify, workers))
            writer = stack.enter_context(
                ThreadPoolExecutor(max_workers=1, thread_name_prefix="match-writer")
            )
            search = SessionMatcher(run.fleet, run.settings, run.method, run.index, verifier)
            pending: Future[None] | None = None
            for task in tasks:
                searched = search(task, run.sample.get(task.query), on_verified)
                if pending is not None:
                    pending.result()
                pending = writer.submit(on_result, searched)
            if pending is not None:
                pending.result()
        return set()


def _drain(ticks: Any, progress: Callable[[int], None] | None) -> None:
    while True:
        try:
            n = ticks.get_nowait()
        except queue.Empty:
            return
        if progress is not None:
            progress(n)

"""The local engine: the units in this process (one worker) or in a pool of worker processes.

Each worker process loads the model once (``spawn``, so no torch state is forked) and sets its
own torch thread count. At most two units per worker are in flight: the parent holds only
their rows when they come back, never scans.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from cvtstream.errors import CvtstreamError
from cvtstream.indexing.plan import Unit
from cvtstream.indexing.worker import DescriptorJob, IndexSpec, UnitOutput, embed_unit

__all__ = ["UnitFailure", "run_local"]

OnOutput = Callable[[UnitOutput], None]
OnFailure = Callable[[Unit, str], None]


class UnitFailure(Exception):
    """A unit that could not be done, with the one-line reason (for the run's report)."""


def run_unit(unit: Unit, job: DescriptorJob, progress: Callable[[int], None] | None) -> UnitOutput:
    """One unit; the project's own errors and OS errors become a :class:`UnitFailure`."""
    try:
        return embed_unit(unit, job, progress)
    except CvtstreamError as exc:
        raise UnitFailure(str(exc)) from exc
    except OSError as exc:
        raise UnitFailure(f"{unit.log}: {exc.strerror or exc}") from exc


_job: DescriptorJob | None = None
_progress: Any = None


def _init(spec: IndexSpec, progress: Any) -> None:
    global _job, _progress
    _job = DescriptorJob.load(spec)
    _progress = progress


def _work(unit: Unit) -> UnitOutput:
    assert _job is not None
    return run_unit(unit, _job, _progress.put if _progress is not None else None)


def run_local(
    units: Iterable[Unit],
    spec: IndexSpec,
    *,
    workers: int,
    on_output: OnOutput,
    on_failure: OnFailure,
    progress: Callable[[int], None] | None = None,
    job: DescriptorJob | None = None,
) -> None:
    """Do ``units``; each result goes to ``on_output`` (or ``on_failure``) in this process."""
    todo = list(units)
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


def _drain(ticks: Any, progress: Callable[[int], None] | None) -> None:
    while True:
        try:
            n = ticks.get_nowait()
        except queue.Empty:
            return
        if progress is not None:
            progress(n)

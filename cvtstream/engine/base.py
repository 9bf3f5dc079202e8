"""What every engine offers (:class:`Engine`), what it is told (:class:`EngineSettings`), and
the work a worker does, written once for all engines: a unit (:func:`run_unit`) and a query
session searched, then verified (:class:`SessionMatcher`)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import Field

from cvtstream.choices import EngineKind
from cvtstream.config import Settings
from cvtstream.errors import CvtstreamError

if TYPE_CHECKING:
    from cvtstream.indexing.plan import Unit
    from cvtstream.indexing.spec import IndexSpec
    from cvtstream.indexing.worker import DescriptorJob, UnitOutput
    from cvtstream.retrieval import FleetIndex, MatchSettings, Prepared, QueryTask, TaskResult
    from cvtstream.verification import VerifySettings
    from cvtstream.verification.verify import Verifier

__all__ = [
    "Engine",
    "EngineKind",
    "EngineSettings",
    "SessionMatcher",
    "UnitFailure",
    "run_unit",
]

OnOutput = Callable[["UnitOutput"], None]
OnFailure = Callable[["Unit", str], None]
OnResult = Callable[["TaskResult"], None]


class EngineSettings(Settings):
    """Where the work runs."""

    what: ClassVar[str] = "engine settings"

    kind: EngineKind = "local"
    workers: int | None = Field(
        default=None,
        ge=1,
        le=1024,
        description="default: local 1; ray: CPUs - 1 (index), nodes (match)",
    )
    address: str | None = Field(default=None, description="ray: an existing cluster")
    num_cpus: int | None = Field(default=None, ge=1, description="ray: a local cluster's CPUs")


class Engine(Protocol):
    """Moves units and query sessions through workers and hands each result back to this
    process, one at a time, so every engine writes the same tables."""

    settings: EngineSettings

    @property
    def in_process(self) -> bool:
        """Whether units run in this process (then a job loaded here is used, not loaded
        again)."""
        ...

    def fit(self, spec: IndexSpec) -> IndexSpec:
        """``spec`` with the model threads this engine's workers should use, where it says
        none and the engine knows before it starts."""
        ...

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
        """Embed ``units``; each result goes to ``on_output`` (or ``on_failure``) here."""
        ...

    def match(
        self,
        run: Prepared,
        tasks: Iterable[QueryTask],
        verify: VerifySettings | None,
        *,
        on_result: OnResult,
        on_verified: Callable[[int], None] | None = None,
    ) -> set[str]:
        """Search ``tasks`` of the prepared run (and verify their candidates when asked), each
        result to ``on_result``; the nodes that did work (none for the local engine)."""
        ...


class UnitFailure(Exception):
    """A unit that could not be done, with the one-line reason (for the run's report)."""


def run_unit(unit: Unit, job: DescriptorJob, progress: Callable[[int], None] | None) -> UnitOutput:
    """One unit; the project's own errors and OS errors become a :class:`UnitFailure`."""
    from cvtstream.indexing.worker import embed_unit

    try:
        return embed_unit(unit, job, progress)
    except CvtstreamError as exc:
        raise UnitFailure(str(exc)) from exc
    except OSError as exc:
        raise UnitFailure(f"{unit.path}: {exc.strerror or exc}") from exc


class SessionMatcher:
    """Searches one query session at a time in an open search index and, with a verifier,
    registers its best candidates where it searched them."""

    def __init__(
        self,
        fleet: FleetIndex,
        settings: MatchSettings,
        method: str,
        index: Any = None,
        verifier: Verifier | None = None,
    ) -> None:
        self.fleet = fleet
        self.settings = settings
        self.method = method
        self.index = index
        self.verifier = verifier

    def __call__(
        self,
        task: QueryTask,
        sample: npt.NDArray[np.int64] | None = None,
        on_verified: Callable[[int], None] | None = None,
    ) -> TaskResult:
        from cvtstream.retrieval import run_task

        each = self.verifier.settings.top if self.verifier is not None else 0
        result = run_task(self.fleet, task, self.settings, self.method, self.index, sample, each)
        if self.verifier is not None:
            result.table = self.verifier(result.table, on_verified)
        return result

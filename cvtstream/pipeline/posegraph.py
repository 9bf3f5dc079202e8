"""The pose-graph job: an index's odometry and its verified loops as g2o, optionally solved.

What ``cvtstream posegraph`` runs: build the graph, add GNSS priors when asked, solve with
GTSAM when asked. It writes the graph as built (``OUT``: the index's poses as vertices, the
initial guess kept), the vertex map beside it (``OUT``'s stem + ``-vertices.csv``: the scan
behind each vertex) and, when solved, the same graph with the optimised values (stem +
``-optimized.g2o``) and a TUM file per session (stem + ``-tum/``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, model_validator

from cvtstream.config import Settings
from cvtstream.posegraph import GnssPriors, GnssSettings, OptimizedGraph, PoseGraph

__all__ = ["PosegraphResult", "PosegraphStage", "run_posegraph"]


class PosegraphStage(Settings):
    """Which index and matches, which sessions, and whether (and how) to solve the graph."""

    what: ClassVar[str] = "posegraph stage"

    index: Path
    matches: Path = Field(description="a matches folder made with verification")
    out: Path = Field(description="the g2o file to write (the graph as built)")
    sessions: list[str] | None = Field(default=None, description="names or globs")
    optimize: bool = False
    anchor: str | None = Field(default=None, description="the session whose frame is kept")
    tum_dir: Path | None = Field(
        default=None, description="default: beside OUT, its stem + '-tum' (graph-tum/)"
    )
    gnss: GnssSettings | None = Field(default=None, description="fixes that hold the graph")
    logs: Path | None = Field(
        default=None, description="gnss: the folder that holds the logs now, if they moved"
    )

    @model_validator(mode="after")
    def _priors_need_a_solve(self) -> PosegraphStage:
        if self.gnss is not None and not self.optimize:
            raise ValueError("gnss needs optimize: the g2o file holds no GNSS priors")
        return self

    @property
    def tum_folder(self) -> Path:
        return self.tum_dir or self.out.parent / f"{self.out.stem}-tum"

    @property
    def optimized_out(self) -> Path:
        """The solved graph's g2o file: ``graph.g2o`` -> ``graph-optimized.g2o``."""
        return self.out.with_name(f"{self.out.stem}-optimized{self.out.suffix or '.g2o'}")

    @property
    def vertex_map(self) -> Path:
        """Which scan each vertex is: ``graph.g2o`` -> ``graph-vertices.csv``."""
        return self.out.with_name(f"{self.out.stem}-vertices.csv")


@dataclass(frozen=True)
class PosegraphResult:
    """The graph as built, its GNSS priors and its solution (when asked for), and the TUM
    files written."""

    stage: PosegraphStage
    graph: PoseGraph
    priors: GnssPriors | None = None
    solved: OptimizedGraph | None = None
    tum: list[Path] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """What ``posegraph --json`` ends with."""
        graph = self.graph
        facts: dict[str, Any] = {
            "out": str(self.stage.out), "vertex_map": str(self.stage.vertex_map),
            "sessions": graph.sessions,
            "vertices": graph.num_vertices, "odometry_edges": len(graph.odometry),
            "loop_edges": len(graph.loops), "skipped": graph.skipped,
        }  # fmt: skip
        if self.priors is not None:
            facts.update(gnss_priors=len(self.priors), gnss_sessions=self.priors.sessions,
                         gnss_problems=self.priors.problems)  # fmt: skip
        if self.solved is not None:
            solved = self.solved
            facts.update(optimized=True, merged=solved.merged, unconnected=solved.unconnected,
                         iterations=solved.iterations, initial_error=solved.initial_error,
                         final_error=solved.final_error, tum=[str(p) for p in self.tum],
                         optimized_out=str(self.stage.optimized_out),
                         odometry_noise=solved.graph.noise.odometry_sigmas(),
                         outlier_loops=len(solved.rejected), datum=solved.datum,
                         gnss_priors_used=solved.gnss_priors)  # fmt: skip
        return facts


def run_posegraph(stage: PosegraphStage) -> PosegraphResult:
    """Build, (solve,) write; GTSAM is imported only to solve."""
    from cvtstream.posegraph import build_graph, gnss_priors, optimize, write_g2o, write_tum
    from cvtstream.posegraph.g2o import write_vertex_map

    graph = build_graph(stage.index, stage.matches, sessions=stage.sessions,
                        unverified_ok=stage.gnss is not None)  # fmt: skip
    priors = None if stage.gnss is None else gnss_priors(graph, stage.index, stage.gnss, stage.logs)
    write_g2o(graph, stage.out)
    write_vertex_map(graph, stage.vertex_map)
    if not stage.optimize:
        return PosegraphResult(stage, graph, priors)
    solved = optimize(graph, anchor=stage.anchor, gnss=priors)
    write_g2o(solved.graph, stage.optimized_out, values=solved.poses)
    tum = write_tum(solved, stage.tum_folder)
    return PosegraphResult(stage, graph, priors, solved, tum)

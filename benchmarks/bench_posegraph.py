"""Loop closures against odometry drift: how much ``cvtstream posegraph --optimize`` takes off.

**The fleet.** A simulated fleet (``cvtstream.synth``, ``--sessions`` sessions x ``--scans``
scans, HDL-32E at 10 Hz, seed 13: base, reverse, lane, partial, repeat, ...). Every log holds
``/odom``, wheel odometry that drifts (a per-session speed scale error of about 1 % and a
yaw-rate bias of about 0.03 deg/s, see ``cvtstream/synth/motion.py``), each session's starting
at its own origin, and ``/ground_truth/pose``, the sensor's true pose in the map.

**The runs.** The fleet is indexed twice with Scan Context, each log as one unit: with
``--poses topic:/odom`` (the "before": each session in its own drifting odometry frame) and
with ``--poses topic:/ground_truth/pose`` (the truth, only for scoring). The odometry index is
matched, each session against all others merged (``top_k`` 5), and each query's best
candidate verified by registration (``VerifySettings()``, the defaults). The pose graph is
built from the odometry index and those matches (default noise model), written as g2o and
solved with GTSAM (default settings: Cauchy kernel on the loops, anchor the first session).

**The figures.** ATE RMSE of the sensor positions against the truth after a rigid alignment
(no scale): per session (each aligned on its own; "pooled" is over all scans), and jointly
(one alignment for the whole fleet: whether the sessions form one map). The trajectories: the
odometry as indexed; the odometry merged rigidly into the anchor's frame over the loops (the
optimiser's initial values); optimised with the defaults (Cauchy kernel, loops left far
outside their noise after a solve dropped and the rest solved again); with the kernel only;
with neither; and, as the bound, with the defaults on the graph without the loops the truth
says are false (more than 2 m off). Also: loop edges and how far each is from the truth's
relative pose, which loops the optimiser dropped, times of every step, and the optimised ATE
for other odometry sigmas. Goal: optimised ATE at most half the odometry's.

**Poses that are right stay right.** The ground-truth index as the odometry, with the same
verified loops, solved with the default noise model (the odometry's sigmas measured from the
loops), with its fixed sigmas alone (5 cm, 1 cm, 0.2 and 0.02 degrees a step) and with the
former model (5 cm and 0.2 degrees a step on every axis); distances to the truth without
alignment. Goal: no worse than the loops' own few centimetres, and no height bias. The sweep
of odometry sigmas uses fixed sigmas.

**With ``--gnss``** the fleet also records ``/gnss/fix`` (a fix 10 times a second: 0.4 m of
white noise on a bias that wanders with a 5 s time constant, 0.5 m a side; see
``cvtstream/synth/fleet.py``), written to ``OUT`` = ``benchmarks/out/posegraph-gnss`` by
default. Two more rows: the graph held by GNSS priors (``GnssSettings()``: one a second, the
fixes' published covariance, Huber kernel) without the loops, and with them. Also the ATE
for other spacings of the priors.

Run ``.venv/bin/python benchmarks/bench_posegraph.py`` (about 3 min on 2 cores, most of it
simulating and verifying; steps already done in ``--out`` are reused). Results:
``OUT/posegraph_results.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from common import machine

from cvtstream.indexing.spec import IndexSpec
from cvtstream.pipeline import index_logs
from cvtstream.pipeline.match import MatchStage, match_index
from cvtstream.posegraph import (
    Edges,
    GnssSettings,
    NoiseModel,
    OptimizeSettings,
    PoseGraph,
    TrajectoryError,
    build_graph,
    gnss_priors,
    optimize,
    read_trajectories,
    trajectory_error,
    write_g2o,
    write_tum,
)
from cvtstream.synth import FleetConfig, write_fleet
from cvtstream.verification import VerifySettings

REPO = Path(__file__).resolve().parent.parent

ODOMETRY = "topic:/odom"
TRUTH = "topic:/ground_truth/pose"
SWEEP_M = (0.02, 0.05, 0.1, 0.2, 0.3, 0.5)
EVERY_S = (0.1, 0.5, 1.0, 2.0, 5.0)  # --gnss: seconds between priors
FALSE_M = 2.0  # a loop edge this far from the truth's relative pose is a false one


def _timed(what: str, seconds: dict[str, float], fn: Any, *args: Any, **kw: Any) -> Any:
    clock = time.perf_counter()
    out = fn(*args, **kw)
    seconds[what] = round(time.perf_counter() - clock, 3)
    print(f"{what}: {seconds[what]:.1f} s", file=sys.stderr)
    return out


def _fleet(folder: Path, config: FleetConfig) -> list[dict[str, Any]]:
    """The simulated logs (written once per config; a marker file says which)."""
    marker = folder / "config.json"
    wanted = config.model_dump(mode="json")
    if marker.exists() and json.loads(marker.read_text()).get("config") == wanted:
        return list(json.loads(marker.read_text())["logs"])
    logs = write_fleet(folder, config)
    described = [
        {
            "session": log.path.stem,
            "kind": log.kind,
            "scans": log.scans,
            "route_m": round(log.route_m, 1),
        }
        for log in logs
    ]
    marker.write_text(json.dumps({"config": wanted, "logs": described}))
    return described


def _loop_errors(graph: PoseGraph, truth: dict[str, Any]) -> tuple[Any, Any]:
    """Each loop edge's distance from the truth's relative pose: translation (m) and rotation
    (deg)."""
    for s in graph.sessions:
        if not np.array_equal(truth[s].seq, graph.vertices[s].seq):
            raise SystemExit(f"{s}: the two indexes hold different scans")
    poses = np.concatenate([truth[s].poses for s in graph.sessions])
    rel = np.linalg.inv(poses[graph.loops.source]) @ poses[graph.loops.target]
    err_t = np.linalg.norm(rel[:, :3, 3] - graph.loops.measurement[:, :3, 3], axis=1)
    cos = (np.einsum("eij,eij->e", rel[:, :3, :3], graph.loops.measurement[:, :3, :3]) - 1) / 2
    return err_t, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _loop_accuracy(graph: PoseGraph, err_t: Any, err_r: Any) -> dict[str, Any]:
    """How far the loop edges are from the truth, and how many are off by more than 2 m
    (false verified loops)."""
    if not len(graph.loops):
        return {"edges": 0}
    owner = graph.owner()
    src, tgt = owner[graph.loops.source], owner[graph.loops.target]
    return {
        "edges": len(graph.loops),
        "cross_session": int((src != tgt).sum()),
        "within_session": int((src == tgt).sum()),
        "translation_error_m": _percentiles(err_t, (50, 90, 99, 100)),
        "rotation_error_deg": _percentiles(err_r, (50, 90, 99, 100)),
        "false_over_2m": int((err_t > FALSE_M).sum()),
        "fitness_m": _percentiles(graph.loops.fitness, (5, 50, 95)),
        "fitness_of_false_m": _percentiles(graph.loops.fitness[err_t > FALSE_M], (0, 50, 100))
        if (err_t > FALSE_M).any()
        else {},
        "per_session": {
            s: int(((src == i) | (tgt == i)).sum()) for i, s in enumerate(graph.sessions)
        },
    }


def _percentiles(values: Any, ps: tuple[int, ...]) -> dict[str, float]:
    return {f"p{p}": round(float(np.percentile(values, p)), 3) for p in ps}


def _ate(err: TrajectoryError) -> dict[str, Any]:
    return {
        "per_session": {s: round(v, 3) for s, v in err.per_session.items()},
        "pooled": round(err.separate, 3),
        "joint": round(err.joint, 3),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    config = FleetConfig(
        sessions=args.sessions, scans_per_session=args.scans, seed=args.seed, gnss=args.gnss
    )
    reused = (out / "fleet" / "config.json").exists()
    logs = _timed("simulate", seconds, _fleet, out / "fleet", config)
    if reused and seconds["simulate"] < 1.0:  # an earlier run's logs: no time to report
        seconds["simulate (reused)"] = seconds.pop("simulate")
    for name, poses in (("odometry", ODOMETRY), ("truth", TRUTH)):
        spec = IndexSpec(descriptor="scancontext", poses=poses)
        result = _timed(f"index ({name})", seconds, index_logs, [out / "fleet"], out / name, spec)
        if result.exit_code != 0:
            raise SystemExit(f"indexing with {poses} failed (exit code {result.exit_code})")
    stage = MatchStage(
        queries=["*"],
        against="all-others",
        top_k=args.top_k,
        out=out / "matches",
        verify=VerifySettings(top=args.verify_top),
    )
    _timed("match + verify", seconds, match_index, out / "odometry", stage)
    graph = _timed("build graph", seconds, build_graph, out / "odometry", out / "matches")
    _timed("write g2o", seconds, write_g2o, graph, out / "graph.g2o")
    solved = _timed("optimize", seconds, optimize, graph)
    _timed("write TUM", seconds, write_tum, solved, out / "tum")
    kernel_only = optimize(graph, settings=OptimizeSettings(reject_chi2=None))
    neither = optimize(graph, settings=OptimizeSettings(kernel="none", reject_chi2=None))
    truth = read_trajectories(out / "truth", graph.sessions)
    err_t, err_r = _loop_errors(graph, truth)
    false = err_t > FALSE_M
    rejected = np.zeros(len(graph.loops), dtype=bool)
    rejected[solved.rejected] = True
    truthful = dataclasses.replace(graph, loops=graph.loops.subset(~false))
    oracle = optimize(truthful)
    ate = {
        "odometry": graph.vertices,
        "odometry_merged": solved.trajectories(initial=True),
        "optimised": solved.trajectories(),
        "kernel_only": kernel_only.trajectories(),
        "neither": neither.trajectories(),
        "oracle": oracle.trajectories(),
    }
    gnss: dict[str, Any] = {}
    if args.gnss:
        priors = _timed("read GNSS", seconds, gnss_priors, graph, out / "odometry")
        with_gnss = _timed("optimize with GNSS", seconds, optimize, graph, gnss=priors)
        no_loops = dataclasses.replace(graph, loops=Edges.empty())
        ate["gnss_loops"] = with_gnss.trajectories()
        ate["gnss_only"] = optimize(no_loops, gnss=priors).trajectories()
        gnss = {
            "priors": with_gnss.gnss_priors,
            "problems": priors.problems,
            "datum": priors.datum,
            "iterations": with_gnss.iterations,
            "rejected": len(with_gnss.rejected),
            "solve_s": round(with_gnss.seconds, 3),
            "every_s_sweep": _every_sweep(graph, no_loops, out, truth),
        }
    return {
        "machine": machine("gtsam", "small_gicp", "numpy"),
        "fleet": {**config.model_dump(mode="json"), "logs": logs},
        "graph": {
            "vertices": graph.num_vertices,
            "odometry_edges": len(graph.odometry),
            "loops": _loop_accuracy(graph, err_t, err_r),
            "skipped": graph.skipped,
        },
        "optimize": {
            "anchor": solved.anchor,
            "merged": solved.merged,
            "unconnected": solved.unconnected,
            "iterations": solved.iterations,
            "initial_error": round(solved.initial_error, 3),
            "final_error": round(solved.final_error, 3),
            "solve_s": round(solved.seconds, 3),
            "rejected": int(rejected.sum()),
            "rejected_false": int((rejected & false).sum()),
            "kept_false": int((~rejected & false).sum()),
            "kernel_only_iterations": kernel_only.iterations,
            "neither_iterations": neither.iterations,
        },
        "ate_m": {name: _ate(trajectory_error(t, truth)) for name, t in ate.items()},
        "odometry_sigma_sweep": _sweep(out, truth),
        "exact_odometry": _exact_odometry(out, truth),
        "gnss": gnss,
        "seconds": seconds,
    }


def _every_sweep(
    graph: PoseGraph, no_loops: PoseGraph, out: Path, truth: dict[str, Any]
) -> dict[str, dict[str, float]]:
    """Pooled and joint ATE with GNSS priors this many seconds apart, with and without loops."""
    sweep = {}
    for every in EVERY_S:
        priors = gnss_priors(graph, out / "odometry", GnssSettings(every_s=every))
        row = {"priors": float(len(priors))}
        for name, g in (("loops", graph), ("no_loops", no_loops)):
            err = trajectory_error(optimize(g, gnss=priors).trajectories(), truth)
            row[f"{name}_pooled"] = round(err.separate, 3)
            row[f"{name}_joint"] = round(err.joint, 3)
        sweep[f"{every}"] = row
    return sweep


#: The noise model before the vertical and tilt sigmas: 5 cm and 0.2 degrees on every axis.
FORMER_NOISE = NoiseModel(
    odometry="fixed", odometry_vertical_sigma_m=0.05, odometry_tilt_sigma_deg=0.2
)
#: The fixed sigmas alone (5 cm, 1 cm, 0.2 and 0.02 degrees a step), not measured.
FIXED_NOISE = NoiseModel(odometry="fixed")


def _exact_odometry(out: Path, truth: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The graph of the ground-truth index with the same verified loops, solved: poses that
    are right must stay right. Distances without any alignment (the anchor's frame is the
    truth's), per session: RMSE, worst, and the mean height offset, m."""
    rows = {}
    for name, noise in (("defaults", NoiseModel()), ("fixed", FIXED_NOISE),
                        ("former", FORMER_NOISE)):  # fmt: skip
        solved = optimize(build_graph(out / "truth", out / "matches", noise=noise))
        per = {}
        for s, t in truth.items():
            d = solved.poses[s][:, :3, 3] - t.poses[:, :3, 3]
            dist = np.linalg.norm(d, axis=1)
            rmse = float(np.sqrt(np.mean(dist**2)))
            per[s] = {"rmse": round(rmse, 3), "max": round(float(dist.max()), 3),
                      "dz": round(float(d[:, 2].mean()), 3)}  # fmt: skip
        rows[name] = per
    return rows


def _sweep(out: Path, truth: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Pooled and joint ATE of the optimised graph for other odometry sigmas (m a step)."""
    sweep = {}
    for sigma in SWEEP_M:
        graph = build_graph(
            out / "odometry",
            out / "matches",
            noise=NoiseModel(odometry="fixed", odometry_sigma_m=sigma),
        )
        err = trajectory_error(optimize(graph).trajectories(), truth)
        sweep[f"{sigma}"] = {"pooled": round(err.separate, 3), "joint": round(err.joint, 3)}
    return sweep


def markdown(results: dict[str, Any]) -> str:
    m, ate, loops = results["machine"], results["ate_m"], results["graph"]["loops"]
    opt = results["optimize"]
    sessions = list(ate["odometry"]["per_session"])
    rows = [
        ("odometry, as indexed", "odometry"),
        ("odometry, merged rigidly over the loops", "odometry_merged"),
        ("optimised (defaults: Cauchy kernel, outlier loops dropped)", "optimised"),
        ("optimised, Cauchy kernel only", "kernel_only"),
        ("optimised, neither", "neither"),
        ("optimised, the false loops removed by the truth (oracle)", "oracle"),
        ("GNSS priors only (no loops), one a second", "gnss_only"),
        ("optimised with loops and GNSS priors (one a second)", "gnss_loops"),
    ]
    rows = [(label, key) for label, key in rows if key in ate]
    lines = [
        f"Measured {m['date_utc']} UTC on `{m['cpu_model']}`, {m['cores']} cores, cvtstream "
        f"`{m['git_head']}`{' (changed)' if m['cvtstream_changed_vs_head'] else ''}, "
        f"GTSAM {m['gtsam']}:",
        "",
        "| ATE RMSE, m | " + " | ".join(f"`{s}`" for s in sessions) + " | pooled | joint |",
        "|---|" + "---|" * (len(sessions) + 2),
    ]
    for label, key in rows:
        a = ate[key]
        cells = [f"{a['per_session'][s]:.2f}" for s in sessions]
        lines.append(
            f"| {label} | " + " | ".join(cells) + f" | {a['pooled']:.2f} | {a['joint']:.2f} |"
        )
    before, merged, after = ate["odometry"], ate["odometry_merged"], ate["optimised"]
    ratio = after["pooled"] / before["pooled"] if before["pooled"] else math.nan
    joint = after["joint"] / merged["joint"] if merged["joint"] else math.nan
    lines += [
        "",
        f"- Graph: {results['graph']['vertices']} vertices, {results['graph']['odometry_edges']} "
        f"odometry edges, {loops['edges']} loop edges ({loops.get('cross_session', 0)} across "
        f"sessions, {loops.get('within_session', 0)} within); loop translation error against "
        f"the truth p50 {loops['translation_error_m']['p50']} m, p99 "
        f"{loops['translation_error_m']['p99']} m, max {loops['translation_error_m']['p100']} "
        f"m; {loops['false_over_2m']} off by more than 2 m.",
        f"- Solve: {opt['iterations']} Levenberg-Marquardt iterations, error "
        f"{opt['initial_error']:.1f} to {opt['final_error']:.1f}, {opt['solve_s']:.2f} s "
        f"(building the factors included); merged {', '.join(opt['merged'])}; unconnected: "
        f"{', '.join(opt['unconnected']) or 'none'}; loops dropped as outliers: "
        f"{opt['rejected']} ({opt['rejected_false']} of them false; false loops kept: "
        f"{opt['kept_false']}).",
        f"- Optimised / odometry: pooled per-session ATE {ratio:.2f}, joint ATE (against the "
        f"rigidly merged odometry) {joint:.2f} (goal: at most 0.5).",
        "- Seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in results["seconds"].items()) + ".",
        "- Odometry sigma (m a step) against the optimised ATE (pooled / joint, m): "
        + ", ".join(
            f"{k}: {v['pooled']:.2f} / {v['joint']:.2f}"
            for k, v in results["odometry_sigma_sweep"].items()
        )
        + ".",
    ]
    exact = results["exact_odometry"]
    lines += [
        "",
        "The ground truth as odometry, with the same verified loops (no alignment; RMSE / worst "
        "/ mean height offset, m): poses that are right must stay right.",
        "",
        "| noise model | " + " | ".join(f"`{s}`" for s in sessions) + " |",
        "|---|" + "---|" * len(sessions),
    ]
    for label, key in (
        ("defaults: odometry measured from the loops", "defaults"),
        ("fixed: 5 cm, 1 cm, 0.2 and 0.02 deg a step", "fixed"),
        ("former: 5 cm and 0.2 deg a step on every axis", "former"),
    ):
        cells = [f"{v['rmse']:.3f} / {v['max']:.3f} / {v['dz']:+.3f}"
                 for v in (exact[key][s] for s in sessions)]  # fmt: skip
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if results["gnss"]:
        g = results["gnss"]
        with_gnss = ate["gnss_loops"]["pooled"] / before["pooled"] if before["pooled"] else math.nan
        lines += [
            f"- GNSS: {g['priors']} priors from `/gnss/fix`, {g['iterations']} iterations, "
            f"{g['solve_s']:.2f} s, {g['rejected']} loops dropped; problems: "
            f"{g['problems'] or 'none'}. Optimised with GNSS / odometry, pooled: "
            f"{with_gnss:.2f} (goal: at most 0.5).",
            "- Seconds between GNSS priors against the ATE (priors; pooled / joint with loops; "
            "pooled / joint without, m): "
            + ", ".join(
                f"{k} s: {int(v['priors'])}; {v['loops_pooled']:.2f} / {v['loops_joint']:.2f}; "
                f"{v['no_loops_pooled']:.2f} / {v['no_loops_joint']:.2f}"
                for k, v in g["every_s_sweep"].items()
            )
            + ".",
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", type=int, default=5)
    parser.add_argument("--scans", type=int, default=300)
    parser.add_argument("--seed", type=int, default=13)
    parser.add_argument("--top-k", type=int, default=5)
    parser.add_argument("--verify-top", type=int, default=1, help="candidates verified a query")
    parser.add_argument("--gnss", action="store_true", help="record /gnss/fix and use it")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = REPO / "benchmarks" / "out" / ("posegraph-gnss" if args.gnss else "posegraph")
    results = run(args)
    (args.out / "posegraph_results.json").write_text(json.dumps(results, indent=1))
    text = markdown(results)
    (args.out / "posegraph_results.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

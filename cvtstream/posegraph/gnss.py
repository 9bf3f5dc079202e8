"""GNSS priors for a pose graph: the absolute reference that loop closures alone lack.

Why: loops between sessions make the sessions agree with each other, but the map they agree
on still carries the drift they share; nothing in odometry or loops says where the fleet
really was. A fix does, to a metre or so, independently of the drift, so a few of them per
session pull the shared drift out, and the solution lands in one east-north-up frame (the
datum), whatever frames the sessions' odometry started in.

Why a prior per ``every_s`` seconds and not per fix: a receiver's error wanders slowly
(multipath, the atmosphere; seconds to minutes), so ten fixes a second are not ten
independent measurements. Taking each at the covariance it publishes counts one error ten
times and bends the trajectory after the receiver's wander. ``every_s`` thins them; the
default, one a second, was set before measuring (``benchmarks/bench_posegraph.py`` sweeps it).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import numpy.typing as npt
from pydantic import Field, field_validator

from cvtstream.config import Settings
from cvtstream.errors import SourceError
from cvtstream.geometry import geodetic_to_enu
from cvtstream.posegraph.graph import PoseGraph
from cvtstream.sources.gnss import Fixes, read_fixes
from cvtstream.store.descriptors import read_session
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.logs import resolve_log

__all__ = ["GnssPriors", "GnssSettings", "gnss_priors"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
_NS = 1_000_000_000


class GnssSettings(Settings):
    """Which fixes become priors, and how sure each is.

    ``sigma_m`` replaces the fixes' own covariance when given; ``unknown_sigma_m`` is used for
    fixes that publish none (covariance type 0). ``kernel_width`` (in sigmas) is the Huber
    kernel's, so that a multipath jump of tens of metres cannot drag a session. ``datum``
    (latitude, longitude, altitude) is the ENU origin; by default the first prior's fix (of
    the first session that has priors).
    """

    what: ClassVar[str] = "gnss settings"

    topic: str = Field(default="/gnss/fix", min_length=1)
    every_s: float = Field(default=1.0, ge=0.0)
    max_gap_s: float = Field(default=1.0, gt=0.0)
    sigma_m: float | None = Field(default=None, gt=0.0)
    unknown_sigma_m: float = Field(default=3.0, gt=0.0)
    kernel_width: float = Field(default=3.0, gt=0.0)
    datum: tuple[float, float, float] | None = None

    @field_validator("datum")
    @classmethod
    def _on_earth(cls, datum: tuple[float, float, float] | None) -> object:
        if datum is not None and not (-90 <= datum[0] <= 90 and -180 <= datum[1] <= 180):
            raise ValueError(f"latitude and longitude out of range: {datum[0]}, {datum[1]}")
        return datum


@dataclass(frozen=True)
class GnssPriors:
    """One prior per chosen vertex: ``enu`` [P, 3] the antenna's position (m) in the datum's
    east-north-up frame, ``sigma_m`` [P, 3] its standard deviations, ``lever_m`` [P, 3] the
    antenna in the scan's sensor frame. ``problems`` names, per session without priors (or
    with a part of them missing), why, in one line."""

    vertex: I64
    enu: F64
    sigma_m: F64
    lever_m: F64
    datum: tuple[float, float, float]
    settings: GnssSettings = field(default_factory=GnssSettings)
    problems: dict[str, str] = field(default_factory=dict)
    sessions: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.vertex.shape[0])


def _spaced(stamps: I64, every_ns: int) -> I64:
    """Indices of ``stamps`` (sorted) at least ``every_ns`` apart, the first one first."""
    chosen, last = [], None
    for k, t in enumerate(stamps.tolist()):
        if last is None or t - last >= every_ns:
            chosen.append(k)
            last = t
    return np.array(chosen, dtype=np.int64)


def gnss_priors(
    graph: PoseGraph,
    index_dir: str | Path,
    settings: GnssSettings | None = None,
    logs: str | Path | None = None,
) -> GnssPriors:
    """GNSS priors for the graph's vertices, read from the logs the index names (under
    ``logs``, the folder holding them now, when given).

    A log that cannot give fixes costs its session those priors, with the reason in
    ``problems``; the rest go on.
    """
    settings = settings or GnssSettings()
    first_id = graph.first_id
    parts = IndexDir(index_dir).sessions()
    problems: dict[str, str] = {}
    found: list[tuple[str, I64, F64, F64, F64]] = []  # session, vertex, geodetic, sigma, lever
    for session, trajectory in graph.vertices.items():
        seq, stamps = trajectory.seq, trajectory.stamp_ns
        table = read_session(parts[session], ["seq", "log", "frame_id"]).sort_by("seq")
        at = np.searchsorted(table.column("seq").to_numpy(), seq)
        stored = np.array(table.column("log").to_pylist(), dtype=object)[at]
        frames = np.array(table.column("frame_id").to_pylist(), dtype=object)[at]
        groups: dict[tuple[str, str], list[int]] = defaultdict(list)
        for k, key in enumerate(zip(stored.tolist(), frames.tolist(), strict=True)):
            groups[key].append(k)
        for (log, frame), rows in groups.items():
            if log is None:  # imported without its logs: no fixes to read
                problems[session] = f"{session}: imported without its logs, no GNSS fixes to read"
                continue
            try:
                fixes = read_fixes(resolve_log(log, index_dir, logs), settings.topic)
            except SourceError as exc:
                problems[session] = str(exc)
                continue
            idx = np.array(rows, dtype=np.int64)
            vertex, geo, sigma, lever, problem = _at_vertices(fixes, frame, stamps[idx], settings)
            found.append((session, first_id[session] + idx[vertex], geo, sigma, lever))
            if problem:
                problems[session] = problem
    keep = [f for f in found if len(f[1])]
    datum = settings.datum
    if datum is None:
        first = keep[0][2][0] if keep else (0.0, 0.0, 0.0)
        datum = (float(first[0]), float(first[1]), float(first[2]))
    if not keep:
        empty = np.zeros((0, 3))
        return GnssPriors(np.zeros(0, np.int64), empty, empty, empty, datum, settings, problems)
    geo = np.concatenate([f[2] for f in keep])
    enu = geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2], *datum)
    return GnssPriors(
        vertex=np.concatenate([f[1] for f in keep]),
        enu=enu,
        sigma_m=np.concatenate([f[3] for f in keep]),
        lever_m=np.concatenate([f[4] for f in keep]),
        datum=datum,
        settings=settings,
        problems=problems,
        sessions=sorted({f[0] for f in keep}, key=graph.sessions.index),
    )


def _at_vertices(
    fixes: Fixes, frame: str, stamps: I64, settings: GnssSettings
) -> tuple[I64, F64, F64, F64, str | None]:
    """Which of one log's scans (at ``stamps``) get a prior, with their interpolated fixes,
    sigmas and lever arms, and what went wrong, if anything."""
    geo, sigma, ok = fixes.interpolate(stamps, round(settings.max_gap_s * _NS))
    usable = np.flatnonzero(ok)
    pick = usable[_spaced(stamps[usable], round(settings.every_s * _NS))]
    problem = None
    if not len(pick):
        problem = f"{fixes.log}: no fix within {settings.max_gap_s} s of any scan"
    if settings.sigma_m is not None:
        sigma[:] = settings.sigma_m
    sigma = np.where(np.isfinite(sigma), sigma, settings.unknown_sigma_m)
    arm = fixes.lever_arm(frame)
    if arm is None:
        problem = (
            f"{fixes.log}: no static transform joins {frame} and the antenna's frame "
            f"{fixes.frame}; the antenna is taken to be at the sensor"
        )
        arm = np.zeros(3)
    return pick, geo[pick], sigma[pick], np.repeat(arm[None], len(pick), axis=0), problem

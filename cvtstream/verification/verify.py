"""Verifying a query session's candidates: scans read back, registered, judged, written back.

The steps, for one matches table (one query session):

1. pick the candidates: every row ranked below ``top`` in its search;
2. look up where each scan lives and its pose (:class:`ScanBook`, from the descriptor table);
3. cut the candidates into batches, sorted so a database scan matched by several queries is
   read and prepared once per batch;
4. in each batch (here, or in a pool of worker processes): read the scans back, prepare each
   once, register every pair from its initial guess, judge it;
5. fill the matches v2 columns, with each relative pose's error where both poses are known.

A scan that cannot be read back makes its candidates *unverifiable* with the reason; a
registration that fails is a *rejected* candidate. Neither stops the run.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from cvtstream.errors import ConfigError, LogNotFoundError
from cvtstream.geometry import quats_from_rotations, scale_rotations
from cvtstream.sources.readback import ScanRef, Unreadable, read_back
from cvtstream.store.descriptors import pose_matrices, read_session
from cvtstream.store.importer import imported
from cvtstream.store.index_dir import IndexDir
from cvtstream.store.logs import resolve_log, resolve_logs
from cvtstream.verification.registration import (
    Cloud,
    VerifySettings,
    accepted,
    prepare,
    register,
    yaw_transform,
)

__all__ = ["ScanBook", "Verifier", "candidates", "require_logs", "verify_table"]

BATCH = 32  # candidates per batch at most: a few dozen prepared scans held at a time
POOL_FROM = 48  # candidates a table needs before worker processes pay for their start
_BOOK_COLUMNS = ["seq", "log", "topic", "stamp_ns", "log_time_ns", "x", "y", "z",
                 "qx", "qy", "qz", "qw"]  # fmt: skip


@dataclass(frozen=True)
class _Session:
    seq: npt.NDArray[np.int64]  # sorted
    stamp_ns: npt.NDArray[np.int64]
    refs: list[ScanRef]
    poses: npt.NDArray[np.float64]  # [n, 4, 4], NaN without a pose

    def half_sweep(self, at: npt.NDArray[np.int64], sign: float) -> npt.NDArray[np.float64]:
        """[n, 4, 4] each scan's own motion from its stamp to mid-sweep (``sign`` +0.5 when
        stamped at the start, -0.5 at the end), from its neighbour's pose; NaN unknown. A
        sweep lasts the session's usual scan interval."""
        n = len(self.seq)
        out = np.full((len(at), 4, 4), np.nan)
        if n < 2:
            return out
        period = float(np.median(np.diff(self.stamp_ns)))
        other = np.where(at + 1 < n, at + 1, at - 1)
        gap = (self.stamp_ns[other] - self.stamp_ns[at]).astype(np.float64)
        fraction = np.divide(sign * period, gap, out=np.full(len(at), np.nan), where=gap != 0)
        step = np.linalg.solve(self.poses[at], self.poses[other])  # NaN without poses
        ok = np.isfinite(step).all(axis=(1, 2)) & (np.abs(gap) <= 3 * period)
        if ok.any():
            out[ok] = np.eye(4)
            out[ok, :3, :3] = scale_rotations(step[ok, :3, :3], fraction[ok])
            out[ok, :3, 3] = step[ok, :3, 3] * fraction[ok, None]
        return out


def without_logs(index_dir: str | Path, session: str) -> str:
    """Why verification cannot read a session's scans back: it was imported without logs."""
    return (f"{index_dir}: session {session} was imported without its logs (no log and topic "
            "columns): verification reads each scan back from its log; import them with log, "
            "topic and log_time_ns, or match without --verify")  # fmt: skip


def require_logs(
    index_dir: str | Path, sessions: Sequence[str], logs: str | Path | None = None
) -> None:
    """Refuse, before anything is searched, to verify sessions imported without their logs
    (what each part's import record says; parts ``cvtstream index`` wrote always have them),
    or whose logs are none of them where the index (or ``logs``) says: one line for a moved
    fleet, not one a candidate (a few missing logs make their candidates unverifiable)."""
    parts = IndexDir(index_dir).sessions()
    names: list[str] = []
    for name in sessions:
        for part in parts.get(name, []):
            record = imported(part)
            if record is not None and not record.get("logs"):
                raise ConfigError(without_logs(index_dir, name))
        if name in parts:
            names += read_session(parts[name], ["log"]).column("log").unique().to_pylist()
    resolve_logs([n for n in names if n is not None], index_dir, logs)


class ScanBook:
    """Where each indexed scan lives and its pose, by (session, seq): the descriptor table's
    small columns, read once per session as it is first needed (never the descriptors).
    A ref's ``log`` is the file to read (the stored path resolved, under ``logs`` if given)."""

    def __init__(self, index_dir: str | Path, logs: str | Path | None = None) -> None:
        self.index_dir = Path(index_dir)
        self.logs = logs
        self.parts = IndexDir(index_dir).sessions()
        self._sessions: dict[str, _Session] = {}
        self._paths: dict[str, str] = {}

    def _path(self, stored: str) -> str:
        """The file to read; a log not found, where it was looked for first (its scans then
        read back as not found: their candidates are unverifiable, the others go on)."""
        if stored not in self._paths:
            try:
                found = resolve_log(stored, self.index_dir, self.logs)
            except LogNotFoundError as exc:
                found = exc.tried[0]
            self._paths[stored] = str(found)
        return self._paths[stored]

    def _session(self, name: str) -> _Session:
        if name not in self._sessions:
            t = read_session(self.parts[name], _BOOK_COLUMNS).sort_by("seq")
            if t.column("log").null_count:
                raise ConfigError(without_logs(self.index_dir, name))
            cols = {c: t.column(c).to_pylist() for c in ("log", "topic")}
            num = {c: t.column(c).to_numpy() for c in ("stamp_ns", "log_time_ns")}
            seq = t.column("seq").to_numpy().astype(np.int64)
            refs = [
                ScanRef(self._path(log), topic, int(s), int(st), int(lt))
                for log, topic, s, st, lt in zip(cols["log"], cols["topic"], seq,
                                                 num["stamp_ns"], num["log_time_ns"], strict=True)
            ]  # fmt: skip
            stamps = num["stamp_ns"].astype(np.int64)
            self._sessions[name] = _Session(seq, stamps, refs, _nan_where_none(*pose_matrices(t)))
        return self._sessions[name]

    def locate(
        self, session: str, seq: npt.ArrayLike, stamp_in_sweep: str = "middle"
    ) -> tuple[list[ScanRef], npt.NDArray[Any], npt.NDArray[Any]]:
        """The refs, poses [n, 4, 4] and motions from stamp to mid-sweep [n, 4, 4] (identity
        for ``middle``; NaN unknown) of ``seq`` in ``session``."""
        if session not in self.parts:
            raise ConfigError(f"{self.index_dir}: no session {session} (the matches name it; "
                              "were they made from another index?)")  # fmt: skip
        s = self._session(session)
        wanted = np.asarray(seq, dtype=np.int64)
        at = np.minimum(np.searchsorted(s.seq, wanted), max(len(s.seq) - 1, 0))
        missing = wanted[s.seq[at] != wanted] if len(s.seq) else wanted
        if len(missing):
            raise ConfigError(
                f"{self.index_dir}: session {session} holds no scan #{int(missing[0])} (the "
                "matches name it; were they made from another index?)"
            )
        if stamp_in_sweep == "middle":
            motion = np.broadcast_to(np.eye(4), (len(at), 4, 4)).copy()
        else:
            motion = s.half_sweep(at, 0.5 if stamp_in_sweep == "start" else -0.5)
        return [s.refs[i] for i in at.tolist()], s.poses[at], motion


def _nan_where_none(
    poses: npt.NDArray[np.float64], ok: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    out: npt.NDArray[np.float64] = np.where(ok[:, None, None], poses, np.nan)
    return out


@dataclass(frozen=True)
class Pair:
    """One candidate to register: the two scans and where to start."""

    row: int  # in the matches table
    query: ScanRef
    db: ScanRef
    init: npt.NDArray[np.float64]


@dataclass(frozen=True)
class Outcome:
    """What verifying one candidate said."""

    row: int
    status: str  # verified | rejected | unverifiable
    reason: str | None = None
    transform: npt.NDArray[np.float64] | None = None
    converged: bool | None = None
    iterations: int | None = None
    fitness: float | None = None
    inlier_ratio: float | None = None


def candidates(table: pa.Table, settings: VerifySettings) -> npt.NDArray[np.int64]:
    """Rows ranked below ``settings.top`` in their search."""
    mask = pc.less(table.column("rank"), settings.top).to_numpy(zero_copy_only=False)
    return np.flatnonzero(mask).astype(np.int64)


def verify_batch(pairs: Sequence[Pair], settings: VerifySettings) -> list[Outcome]:
    """Read, prepare (each scan once) and register ``pairs``."""
    unique = list(dict.fromkeys([p.query for p in pairs] + [p.db for p in pairs]))
    read = dict(zip(unique, read_back(unique), strict=True))
    clouds: dict[ScanRef, Cloud | str] = {}
    for ref, got in read.items():
        if isinstance(got, Unreadable):
            clouds[ref] = got.reason
            continue
        try:
            clouds[ref] = prepare(got, settings)
        except (ValueError, RuntimeError) as exc:
            clouds[ref] = f"{ref.log}: {ref.topic} #{ref.seq}: cannot be prepared: {exc}"
    return [_register(p, clouds[p.query], clouds[p.db], settings) for p in pairs]


def _register(p: Pair, query: Cloud | str, db: Cloud | str, settings: VerifySettings) -> Outcome:
    for scan in (query, db):
        if isinstance(scan, str):
            return Outcome(p.row, "unverifiable", scan)
    assert isinstance(query, Cloud) and isinstance(db, Cloud)
    try:
        reg = register(db, query, p.init, settings)
        why = accepted(reg, settings)
    except (ValueError, RuntimeError) as exc:
        return Outcome(p.row, "rejected", f"registration failed: {exc}")
    return Outcome(
        p.row, "verified" if why is None else "rejected", why, reg.transform, reg.converged,
        reg.iterations, reg.fitness, reg.inlier_ratio,
    )  # fmt: skip


class Verifier:
    """Verifies tables in this process or in a pool of ``workers`` processes (``spawn``, each
    registering with ``settings.threads`` threads); a context manager owning the pool."""

    def __init__(self, index_dir: str | Path, settings: VerifySettings, workers: int = 1) -> None:
        self.book = ScanBook(index_dir, settings.logs)
        self.settings = settings
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> Verifier:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def _map(self, batches: list[list[Pair]]) -> Iterator[list[Outcome]]:
        if self.workers <= 1 or sum(map(len, batches)) < POOL_FROM:
            yield from (verify_batch(b, self.settings) for b in batches)
            return
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        yield from self._pool.map(verify_batch, batches, [self.settings] * len(batches))

    def __call__(self, table: pa.Table, progress: Callable[[int], None] | None = None) -> pa.Table:
        return verify_table(table, self.book, self.settings, self._map, progress, self.workers)


@dataclass
class _Known:
    """The candidates' poses and motions to mid-sweep, query and database [n, 4, 4] each."""

    q_pose: npt.NDArray[np.float64]
    d_pose: npt.NDArray[np.float64]
    q_motion: npt.NDArray[np.float64]
    d_motion: npt.NDArray[np.float64]

    def truth(self, i: int) -> npt.NDArray[np.float64] | None:
        """The ground-truth relative pose at the stamps, T_db_query, when both poses exist."""
        if np.isfinite(self.q_pose[i]).all() and np.isfinite(self.d_pose[i]).all():
            return np.linalg.solve(self.d_pose[i], self.q_pose[i])
        return None

    def to_stamps(self, i: int, mid: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """A mid-sweep relative pose moved to the scans' stamps (as it is where a motion is
        unknown): T_stamp = M_db @ T_mid @ inverse(M_query)."""
        md, mq = self.d_motion[i], self.q_motion[i]
        if not (np.isfinite(md).all() and np.isfinite(mq).all()):
            return mid
        out: npt.NDArray[np.float64] = md @ mid @ np.linalg.inv(mq)
        return out


def _pairs(
    table: pa.Table, rows: npt.NDArray[np.int64], book: ScanBook, settings: VerifySettings
) -> tuple[list[Pair], _Known]:
    """The candidates' pairs, and what the index knows of their poses."""
    picked = table.take(pa.array(rows))
    n = len(rows)
    refs: dict[str, list[ScanRef]] = {}
    arrays = {k: np.full((n, 4, 4), np.nan) for k in ("q_pose", "d_pose", "q_motion", "d_motion")}
    for side, prefix in (("q", "query"), ("d", "db")):
        names = np.asarray(picked.column(f"{prefix}_session").to_pylist(), dtype=object)
        seqs = picked.column(f"{prefix}_seq").to_numpy()
        found: list[ScanRef | None] = [None] * n
        for name in dict.fromkeys(names.tolist()):
            at = np.flatnonzero(names == name)
            located, pose, motion = book.locate(name, seqs[at], settings.stamp_in_sweep)
            for i, ref in zip(at.tolist(), located, strict=True):
                found[i] = ref
            arrays[f"{side}_pose"][at] = pose
            arrays[f"{side}_motion"][at] = motion
        refs[side] = [r for r in found if r is not None]
    known = _Known(**arrays)
    yaw = picked.column("yaw_deg").to_numpy(zero_copy_only=False).astype(np.float64)
    pairs = []
    for i in range(n):
        init = yaw_transform(yaw[i]) if math.isfinite(yaw[i]) else np.eye(4)
        prior = known.truth(i) if settings.init == "prior" else None
        if prior is not None:  # the prior is at the stamps; registration works at mid-sweep
            md, mq = known.d_motion[i], known.q_motion[i]
            ok = np.isfinite(md).all() and np.isfinite(mq).all()
            init = np.linalg.inv(md) @ prior @ mq if ok else prior
        pairs.append(Pair(int(rows[i]), refs["q"][i], refs["d"][i], init))
    return pairs, known


def verify_table(
    table: pa.Table,
    book: ScanBook,
    settings: VerifySettings,
    run: Callable[[list[list[Pair]]], Iterator[list[Outcome]]] | None = None,
    progress: Callable[[int], None] | None = None,
    workers: int = 1,
) -> pa.Table:
    """``table`` (matches v2) with its candidates verified."""
    rows = candidates(table, settings)
    if not len(rows):
        return table
    pairs, known = _pairs(table, rows, book, settings)
    order = sorted(range(len(pairs)), key=lambda i: (pairs[i].db.log, pairs[i].db.log_time_ns))
    size = min(BATCH, max(8, -(-len(order) // (4 * max(workers, 1)))))  # ~4 batches a worker
    batches = [[pairs[i] for i in order[k : k + size]] for k in range(0, len(order), size)]
    outcomes: dict[int, Outcome] = {}
    for done in (run or (lambda b: (verify_batch(x, settings) for x in b)))(batches):
        outcomes.update((o.row, o) for o in done)
        if progress is not None:
            progress(len(done))
    return _fill(table, [outcomes[int(r)] for r in rows.tolist()], known)


def _fill(table: pa.Table, outcomes: list[Outcome], known: _Known) -> pa.Table:
    """The matches v2 columns of ``outcomes`` (one per candidate, in ``known``'s order)."""
    n = table.num_rows
    status: list[str | None] = [None] * n
    reason: list[str | None] = [None] * n
    verified: list[bool | None] = [None] * n
    converged: list[bool | None] = [None] * n
    iterations: list[int | None] = [None] * n
    fitness = np.full(n, np.nan, np.float32)
    inliers = np.full(n, np.nan, np.float32)
    rel = np.full((n, 7), np.nan)
    turns = np.full((n, 3, 3), np.nan)
    err = np.full((n, 2), np.nan)
    for i, o in enumerate(outcomes):
        r = o.row
        status[r], reason[r], converged[r], iterations[r] = (
            o.status,
            o.reason,
            o.converged,
            o.iterations,
        )
        verified[r] = None if o.status == "unverifiable" else o.status == "verified"
        if o.fitness is not None and o.inlier_ratio is not None:
            fitness[r], inliers[r] = o.fitness, o.inlier_ratio
        if o.transform is not None:
            found = known.to_stamps(i, o.transform)
            rel[r, :3], turns[r] = found[:3, 3], found[:3, :3]
            truth = known.truth(i)
            if truth is not None:
                err[r] = pose_error(truth, found)
    registered = np.isfinite(rel[:, 0])
    if registered.any():
        rel[registered, 3:] = quats_from_rotations(turns[registered])

    def floats(a: npt.NDArray[Any], kind: pa.DataType) -> pa.Array:
        return pa.array(a, kind, mask=~np.isfinite(a))

    new = {
        "verify_status": pa.array(status, pa.string()),
        "verify_reason": pa.array(reason, pa.string()),
        "verified": pa.array(verified, pa.bool_()),
        "converged": pa.array(converged, pa.bool_()),
        "iterations": pa.array(iterations, pa.int32()),
        "fitness": floats(fitness, pa.float32()),
        "inlier_ratio": floats(inliers, pa.float32()),
        **{name: floats(rel[:, k], pa.float64()) for k, name in enumerate(
            ("rel_x", "rel_y", "rel_z", "rel_qx", "rel_qy", "rel_qz", "rel_qw"))},
        "pose_error_m": floats(err[:, 0], pa.float64()),
        "pose_error_deg": floats(err[:, 1], pa.float64()),
    }  # fmt: skip
    for name, column in new.items():
        table = table.set_column(table.schema.get_field_index(name), name, column)
    return table


def pose_error(
    truth: npt.NDArray[np.float64], found: npt.NDArray[np.float64]
) -> tuple[float, float]:
    """(translation m, rotation degrees) between two relative poses."""
    e = np.linalg.solve(truth, found)
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(e[:3, :3])) - 1) / 2))))
    return float(np.linalg.norm(e[:3, 3])), angle

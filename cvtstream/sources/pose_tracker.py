"""A streaming pose tracker: fed pose samples in log order, it answers world-from-sensor.

A scan needs its pose at its header stamp, interpolated between the samples around it; the
tracker answers while the log is still being read, with bounded memory (old samples are
pruned), so a reader never loads a whole log's poses first.
"""

from __future__ import annotations

import bisect
import enum
import math
from dataclasses import dataclass

import numpy as np

from cvtstream.errors import ConfigError
from cvtstream.geometry import Matrix, geodetic_to_enu, interpolate_pose, inverse
from cvtstream.sources.pose_samples import (
    FixSample,
    PoseSample,
    Sample,
    TransformSample,
    clean_frame_id,
)
from cvtstream.sources.pose_source import (
    Auto,
    NavSatFix,
    NoPoses,
    Tf,
    Topic,
    TrackedSource,
)

__all__ = ["LookupStatus", "PoseLookup", "PoseTracker"]


class LookupStatus(enum.Enum):
    """Whether a pose lookup has its answer now, may get one later, or never will."""

    READY = "ready"
    WAIT = "wait"
    NONE = "none"


@dataclass(frozen=True, eq=False)
class PoseLookup:
    """Answer of :meth:`PoseTracker.lookup`.

    ``matrix`` is world_from_frame (READY only). ``source`` says where the answer came from or
    was sought ("tf:map->velodyne", "topic:/odom", "navsatfix:/gps/fix"). ``reason`` says why
    there is no matrix (set for WAIT and NONE).
    """

    status: LookupStatus
    matrix: Matrix | None
    source: str | None
    reason: str | None


class _Series:
    """Stamp-sorted poses of one dynamic edge or topic, pruned from the old end."""

    __slots__ = ("mats", "pruned", "stamps")

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.mats: list[Matrix] = []
        self.pruned = False

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, stamp: int, matrix: Matrix, horizon_ns: int) -> None:
        stamps = self.stamps
        if not stamps or stamp > stamps[-1]:
            stamps.append(stamp)
            self.mats.append(matrix)
        else:
            i = bisect.bisect_left(stamps, stamp)
            if stamps[i] == stamp:
                self.mats[i] = matrix  # a re-sent stamp: the later message wins
            else:
                stamps.insert(i, stamp)
                self.mats.insert(i, matrix)
        if stamps[0] < stamps[-1] - horizon_ns:
            # Drop in batches: deleting a list prefix is O(n), so only do it once a quarter of
            # the list (or 64 samples) has gone stale. Memory stays within ~4/3 of the horizon.
            i = bisect.bisect_right(stamps, stamps[-1] - horizon_ns) - 1
            if i >= 64 or 4 * i >= len(stamps):
                self.drop_first(i)

    def drop_first(self, count: int) -> None:
        if count > 0:
            del self.stamps[:count]
            del self.mats[:count]
            self.pruned = True

    def prune(self, before_ns: int) -> None:
        """Keep the last sample at or before before_ns and everything after it."""
        self.drop_first(bisect.bisect_right(self.stamps, before_ns) - 1)

    def at(self, stamp: int) -> tuple[LookupStatus, Matrix | None, str | None]:
        stamps = self.stamps
        if not stamps:
            return LookupStatus.WAIT, None, "no samples yet"
        if stamp < stamps[0]:
            if self.pruned:
                return LookupStatus.NONE, None, "older than the pose buffer horizon (pruned)"
            return LookupStatus.NONE, None, "before first pose"
        if stamp > stamps[-1]:
            return LookupStatus.WAIT, None, "after last pose"
        i = bisect.bisect_right(stamps, stamp) - 1
        if stamps[i] == stamp:
            return LookupStatus.READY, self.mats[i], None
        m = interpolate_pose(stamps[i], self.mats[i], stamps[i + 1], self.mats[i + 1], stamp)
        return LookupStatus.READY, m, None


class _Edge:
    """One parent->child tf edge: a constant matrix (static) or a series (dynamic)."""

    __slots__ = ("series", "static")

    def __init__(self) -> None:
        self.static: Matrix | None = None
        self.series: _Series | None = None


@dataclass
class _FixTopic:
    origin: tuple[float, float, float] | None
    series: _Series


_Partial = tuple[LookupStatus, Matrix | None, str | None]

_AUTO = Auto()
_IDENTITY = np.eye(4, dtype=np.float64)
_IDENTITY.setflags(write=False)


class PoseTracker:
    """Streaming pose lookup: fed pose samples in log order, answers world-from-sensor at a stamp.

    Bounded memory: samples older than the horizon are pruned (keep one sample before it per
    edge/source). The horizon is measured from the newest stamp of each edge or topic, so one
    source with a skewed clock cannot empty the others.

    ``source`` picks where poses come from:

    - :class:`Tf`: the tf tree. World is ``fixed_frame`` when given, else the root of the tree
      holding the frame *at lookup time* (pass ``fixed_frame="map"`` for nav2 logs, whose early
      scans may predate the first map->odom). Each edge on the path is interpolated at the
      stamp; static edges are constant. A child published under a new parent is reparented
      (the latest parent wins, as in ROS).
    - :class:`Topic`: that pose topic's trajectory. When its samples name a child frame
      (Odometry's child_frame_id) other than the scan's frame, the tf path child->frame is
      composed on the right; without a child (PoseStamped) the pose is the sensor pose.
    - :class:`NavSatFix`: ENU metres from the topic's first fix with status >= 0 (fixes
      with status < 0 or non-finite values are ignored), identity rotation, linear in time.
    - :class:`Auto`: tf when the frame appears in the tf tree; else the first PoseStamped /
      PoseWithCovarianceStamped topic seen, else the first Odometry topic; else the first
      NavSatFix topic with a fix; else nothing. Decided afresh at each lookup from what has been
      seen so far.
    - :class:`NoPoses`: every lookup is NONE.
    """

    def __init__(
        self,
        source: TrackedSource = _AUTO,
        *,
        fixed_frame: str | None = None,
        horizon_ns: int = 10_000_000_000,
    ) -> None:
        self._source = source
        if horizon_ns <= 0:
            raise ConfigError(f"pose horizon must be positive, got {horizon_ns} ns")
        self._fixed = clean_frame_id(fixed_frame) if fixed_frame else None
        self._horizon = int(horizon_ns)
        self._edges: dict[tuple[str, str], _Edge] = {}  # (parent, child) -> edge
        self._parent: dict[str, str] = {}  # child -> current parent
        self._frames: set[str] = set()  # every frame named by an edge
        self._topics: dict[str, tuple[str | None, _Series]] = {}  # topic -> (child, series)
        self._fixes: dict[str, _FixTopic] = {}

    def add(self, sample: Sample) -> None:
        """Take one sample; samples the configured source can never use are dropped."""
        source = self._source
        if isinstance(sample, TransformSample):
            if isinstance(source, Auto | Tf | Topic):  # a topic's child frame may need tf
                self._add_tf(sample)
        elif isinstance(sample, PoseSample):
            if isinstance(source, Auto) or (
                isinstance(source, Topic) and source.name == sample.source
            ):
                entry = self._topics.get(sample.source)
                if entry is None:
                    entry = (sample.child, _Series())
                elif entry[0] != sample.child:
                    entry = (sample.child, entry[1])  # the latest child frame wins
                self._topics[sample.source] = entry
                entry[1].add(sample.stamp_ns, sample.matrix, self._horizon)
        elif isinstance(source, Auto) or (
            isinstance(source, NavSatFix) and source.name == sample.source
        ):
            self._add_fix(sample)

    def _add_tf(self, s: TransformSample) -> None:
        parent, child = clean_frame_id(s.parent), clean_frame_id(s.child)
        key = (parent, child)
        edge = self._edges.get(key)
        if edge is None:
            edge = self._edges[key] = _Edge()
        self._parent[child] = parent
        self._frames.add(parent)
        self._frames.add(child)
        if s.static:
            edge.static = s.matrix
            edge.series = None
        else:
            edge.static = None
            if edge.series is None:
                edge.series = _Series()
            edge.series.add(s.stamp_ns, s.matrix, self._horizon)

    def _add_fix(self, s: FixSample) -> None:
        if s.status < 0 or not all(math.isfinite(v) for v in (s.latitude, s.longitude, s.altitude)):
            return
        entry = self._fixes.get(s.source)
        if entry is None:
            entry = self._fixes[s.source] = _FixTopic(None, _Series())
        if entry.origin is None:
            entry.origin = (s.latitude, s.longitude, s.altitude)
        lat0, lon0, alt0 = entry.origin
        m = np.eye(4, dtype=np.float64)
        m[:3, 3] = geodetic_to_enu(s.latitude, s.longitude, s.altitude, lat0, lon0, alt0)
        entry.series.add(s.stamp_ns, m, self._horizon)

    def prune(self, before_ns: int) -> None:
        """Drop samples no future lookup at >= before_ns needs (keeps one before, per series)."""
        for edge in self._edges.values():
            if edge.series is not None:
                edge.series.prune(before_ns)
        for _, series in self._topics.values():
            series.prune(before_ns)
        for fix in self._fixes.values():
            fix.series.prune(before_ns)

    @property
    def sample_count(self) -> int:
        """Samples held now (static edges count one each): the measure of the tracker's memory."""
        n = 0
        for edge in self._edges.values():
            n += 1 if edge.static is not None else len(edge.series or ())
        n += sum(len(series) for _, series in self._topics.values())
        n += sum(len(fix.series) for fix in self._fixes.values())
        return n

    def _ancestors(self, frame: str) -> list[str] | None:
        """[frame, parent, ..., root]; None on a cycle (a broken tree that may still heal)."""
        path = [frame]
        seen = {frame}
        parent = self._parent.get(frame)
        while parent is not None:
            if parent in seen:
                return None
            path.append(parent)
            seen.add(parent)
            parent = self._parent.get(parent)
        return path

    def _down(self, path: list[str], stamp: int) -> _Partial:
        """top_from_bottom along ``path`` = [bottom, ..., top], composing each edge at stamp."""
        result = _IDENTITY
        pending: str | None = None
        for i in range(len(path) - 1, 0, -1):
            parent, child = path[i], path[i - 1]
            edge = self._edges[(parent, child)]
            if edge.static is not None:
                m: Matrix | None = edge.static
            else:
                assert edge.series is not None
                status, m, why = edge.series.at(stamp)
                if status is LookupStatus.NONE:
                    return status, None, f"tf {parent}->{child}: {why}"
                if status is LookupStatus.WAIT:
                    pending = pending or f"tf {parent}->{child}: {why}"
                    continue
            if pending is None:
                assert m is not None
                result = result @ m
        if pending is not None:
            return LookupStatus.WAIT, None, pending
        return LookupStatus.READY, np.array(result, dtype=np.float64), None

    def _relative(self, target: str, frame: str, stamp: int) -> _Partial:
        """target_from_frame at stamp through the tf tree (via their lowest common ancestor)."""
        if target == frame:
            return LookupStatus.READY, np.eye(4, dtype=np.float64), None
        up_frame = self._ancestors(frame)
        up_target = self._ancestors(target)
        if up_frame is None or up_target is None:
            return LookupStatus.WAIT, None, f"tf tree above {frame!r} has a cycle"
        in_target = {f: k for k, f in enumerate(up_target)}
        i = next((k for k, f in enumerate(up_frame) if f in in_target), -1)
        if i < 0:
            return (
                LookupStatus.WAIT,
                None,
                f"frame {frame!r} not connected to {target!r} in the tf tree",
            )
        j = in_target[up_frame[i]]
        s1, lca_from_frame, w1 = self._down(up_frame[: i + 1], stamp)
        if j == 0:
            return s1, lca_from_frame, w1
        s2, lca_from_target, w2 = self._down(up_target[: j + 1], stamp)
        if s1 is LookupStatus.NONE:
            return s1, None, w1
        if s2 is LookupStatus.NONE:
            return s2, None, w2
        if lca_from_frame is None or lca_from_target is None:
            return LookupStatus.WAIT, None, w1 or w2
        return LookupStatus.READY, inverse(lca_from_target) @ lca_from_frame, None

    def _lookup_tf(self, frame: str, stamp: int) -> tuple[_Partial, str]:
        if frame not in self._frames:
            return (
                (LookupStatus.WAIT, None, f"frame {frame!r} not connected to the tf tree"),
                "tf",
            )
        if self._fixed is not None:
            world = self._fixed
        else:
            path = self._ancestors(frame)
            if path is None:
                return (LookupStatus.WAIT, None, f"tf tree above {frame!r} has a cycle"), "tf"
            world = path[-1]
        return self._relative(world, frame, stamp), f"tf:{world}->{frame}"

    def _lookup_topic(self, topic: str, frame: str, stamp: int) -> _Partial:
        entry = self._topics.get(topic)
        if entry is None:
            return LookupStatus.WAIT, None, f"no samples on {topic}"
        child, series = entry
        status, m, why = series.at(stamp)
        if status is LookupStatus.NONE:
            return status, None, why
        if child is None or child == frame:
            return status, (None if m is None else np.array(m, dtype=np.float64)), why
        s2, child_from_frame, why2 = self._relative(child, frame, stamp)
        if s2 is LookupStatus.NONE:
            return s2, None, why2
        if status is LookupStatus.WAIT:
            return status, None, why
        if child_from_frame is None:
            return LookupStatus.WAIT, None, f"{why2} (child frame of {topic})"
        assert m is not None
        return LookupStatus.READY, m @ child_from_frame, None

    def _lookup_fix(self, topic: str, stamp: int) -> _Partial:
        entry = self._fixes.get(topic)
        if entry is None:
            return LookupStatus.WAIT, None, f"no fix with status >= 0 on {topic}"
        status, m, why = entry.series.at(stamp)
        return status, (None if m is None else np.array(m, dtype=np.float64)), why

    def _auto_source(self, frame: str) -> Tf | Topic | NavSatFix | None:
        if frame in self._frames:
            return Tf()
        for topic, (child, _) in self._topics.items():
            if child is None:
                return Topic(topic)
        for topic in self._topics:
            return Topic(topic)
        for topic in self._fixes:
            return NavSatFix(topic)
        return None

    def lookup(self, frame_id: str, stamp_ns: int, *, final: bool = False) -> PoseLookup:
        """world_from_frame_id at stamp_ns, or why not (yet).

        READY: the matrix, interpolated between the samples bracketing the stamp on every
        dynamic edge or topic it needs (static tf edges are constant; no extrapolation).
        WAIT: may still come, because later samples have not been seen yet (a dynamic
        edge/topic whose newest sample is older than the stamp, a frame not yet connected, no
        source seen yet). NONE: never will (the stamp is before the first kept sample of a
        needed series, the source is :class:`NoPoses`, ...). With ``final=True`` (end of log, or the
        caller's buffer is full) WAIT is never returned: READY if possible, else NONE with the
        reason it was waiting for.
        """
        frame = clean_frame_id(frame_id)
        stamp = int(stamp_ns)
        chosen = self._source
        if isinstance(chosen, NoPoses):
            return PoseLookup(LookupStatus.NONE, None, None, "pose source disabled ('none')")
        if isinstance(chosen, Auto):
            found = self._auto_source(frame)
            if found is None:
                status = LookupStatus.NONE if final else LookupStatus.WAIT
                return PoseLookup(status, None, None, "no pose source")
            chosen = found
        if isinstance(chosen, Tf):
            (status, m, why), source = self._lookup_tf(frame, stamp)
        elif isinstance(chosen, Topic):
            status, m, why = self._lookup_topic(chosen.name, frame, stamp)
            source = str(chosen)
        else:
            status, m, why = self._lookup_fix(chosen.name, stamp)
            source = str(chosen)
        if status is LookupStatus.READY:
            return PoseLookup(status, m, source, None)
        if final:
            status = LookupStatus.NONE
        return PoseLookup(status, None, source, why)

"""GNSS fixes out of a log: the earth-fixed reference a fleet's pose graph is anchored to.

Why a reader of its own: the pose tracker turns fixes into poses scan by scan, each log in its
own east-north-up frame (from its first fix), without their uncertainty. A pose graph over a
fleet needs every session's fixes in one frame, how sure each is, and where the antenna sits
on the vehicle relative to the LiDAR. Only the fix topic and the static transforms are read,
through the chunk index; a log's fixes are small (10 Hz, five numbers each), so they are held.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cvtstream.errors import MessageDecodeError, SourceError
from cvtstream.geometry import Matrix, inverse
from cvtstream.sources.logs import AnyLog, open_log
from cvtstream.sources.messages import MessageDecoder
from cvtstream.sources.pose_messages import FIX_SCHEMAS, is_static_topic, samples_from_message
from cvtstream.sources.pose_samples import FixSample, TransformSample

__all__ = ["Fixes", "read_fixes"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Fixes:
    """One log's usable fixes, in stamp order.

    ``geodetic`` [N, 3] is latitude, longitude (degrees) and ellipsoidal altitude (m) as
    published; ``sigma_m`` [N, 3] the east, north and up standard deviations the messages give
    (NaN where a message says its covariance is unknown). ``frame`` is the antenna's frame
    (the first fix's ``frame_id``); ``statics`` the log's static transforms, parent_from_child
    by (parent, child), for the lever arm. ``dropped`` counts the fixes left out: no fix
    (status < 0), a non-finite value, or a message that does not decode.
    """

    log: str
    topic: str
    frame: str
    stamp_ns: I64
    geodetic: F64
    sigma_m: F64
    statics: Mapping[tuple[str, str], Matrix]
    dropped: int = 0

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    def interpolate(
        self, stamps_ns: npt.ArrayLike, max_gap_ns: int
    ) -> tuple[F64, F64, npt.NDArray[np.bool_]]:
        """Geodetic positions and sigmas at ``stamps_ns``, linear between the two fixes around
        each stamp; ``ok`` is False where a stamp lies outside the fixes or between two fixes
        more than ``max_gap_ns`` apart (a tunnel: no position is made up there)."""
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        if not len(self):
            none = np.full((len(t), 3), np.nan)
            return none, none.copy(), np.zeros(len(t), dtype=bool)
        hi = np.searchsorted(self.stamp_ns, t, side="left")
        exact = (hi < len(self)) & (self.stamp_ns[np.minimum(hi, len(self) - 1)] == t)
        lo = np.where(exact, hi, hi - 1)
        inside = (lo >= 0) & (hi < len(self))
        lo_c, hi_c = np.clip(lo, 0, len(self) - 1), np.clip(hi, 0, len(self) - 1)
        gap = self.stamp_ns[hi_c] - self.stamp_ns[lo_c]
        ok = inside & (gap <= max_gap_ns)
        span = np.where(gap > 0, gap, 1).astype(np.float64)
        alpha = np.where(gap > 0, (t - self.stamp_ns[lo_c]) / span, 0.0)[:, None]
        out = (1.0 - alpha) * self.geodetic[lo_c] + alpha * self.geodetic[hi_c]
        sigma = np.fmax(self.sigma_m[lo_c], self.sigma_m[hi_c])
        out[~ok] = np.nan
        sigma[~ok] = np.nan
        return out, sigma, ok

    def lever_arm(self, sensor_frame: str) -> F64 | None:
        """The antenna's position (m) in ``sensor_frame``, from the static transforms; None
        when they do not join the two frames."""
        if sensor_frame.lstrip("/") == self.frame:
            return np.zeros(3)
        a, b = self._root_from(sensor_frame.lstrip("/")), self._root_from(self.frame)
        if a is None or b is None or a[0] != b[0]:
            return None
        sensor_from_antenna = inverse(a[1]) @ b[1]
        arm: F64 = sensor_from_antenna[:3, 3].copy()
        return arm

    def _root_from(self, frame: str) -> tuple[str, Matrix] | None:
        parent = {child: (p, m) for (p, child), m in self.statics.items()}
        pose, seen = np.eye(4), {frame}
        while frame in parent:
            frame, m = parent[frame][0], parent[frame][1]
            if frame in seen:
                return None  # a cycle: no answer
            seen.add(frame)
            pose = m @ pose
        return frame, pose


def read_fixes(path: str | Path, topic: str) -> Fixes:
    """The fixes of ``topic`` in the log at ``path``; SourceError (naming the log) when it
    cannot be read, has no such topic, or no usable fix on it."""
    mcap = open_log(path)
    channels = {c.topic for c in mcap.topics().values()}
    if channels and topic not in channels:
        fix_topics = _fix_topics(mcap)
        hint = f"; its NavSatFix topics: {', '.join(fix_topics)}" if fix_topics else ""
        raise SourceError(path, f"no topic {topic}{hint}")
    # Without a summary the channels are unknown until read: read them all, keep these.
    wanted = [topic, *sorted(t for t in channels if is_static_topic(t))] if channels else None
    decoder = MessageDecoder()
    fixes: list[FixSample] = []
    edges: dict[tuple[str, str], Matrix] = {}
    dropped = 0
    for msg in mcap.messages(topics=wanted):
        if msg.topic != topic and not is_static_topic(msg.topic):
            continue
        schema = msg.schema.name if msg.schema is not None else ""
        try:
            samples = samples_from_message(schema, msg.topic, decoder.decode(msg))
        except MessageDecodeError:
            dropped += msg.topic == topic  # one bad fix costs that fix, not the log's others
            continue
        for s in samples:
            if isinstance(s, TransformSample) and s.static:
                edges[(s.parent, s.child)] = s.matrix
            elif isinstance(s, FixSample) and s.source == topic:
                values = (s.latitude, s.longitude, s.altitude)
                if s.status >= 0 and np.isfinite(values).all():
                    fixes.append(s)
                else:
                    dropped += 1
    if mcap.damage:
        raise SourceError(path, f"damaged while reading {topic}: {mcap.damage[0]}")
    if not fixes:
        what = f"{dropped} messages, none with a fix" if dropped else "no NavSatFix message"
        raise SourceError(path, f"{topic} holds {what}")
    fixes.sort(key=lambda s: s.stamp_ns)
    variance = np.array([s.variance_enu or (np.nan,) * 3 for s in fixes], dtype=np.float64)
    return Fixes(
        log=str(path),
        topic=topic,
        frame=fixes[0].frame,
        stamp_ns=np.array([s.stamp_ns for s in fixes], dtype=np.int64),
        geodetic=np.array([(s.latitude, s.longitude, s.altitude) for s in fixes]),
        sigma_m=np.sqrt(variance),
        statics=edges,
        dropped=dropped,
    )


def _fix_topics(mcap: AnyLog) -> list[str]:
    schemas = mcap.summary.schemas if mcap.summary else {}
    return sorted(
        c.topic
        for c in mcap.topics().values()
        if c.schema_id in schemas and schemas[c.schema_id].name in FIX_SCHEMAS
    )

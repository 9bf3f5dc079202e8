"""Scans out of logs: point clouds decoded, each with its pose at its own stamp.

One pass per log. Clouds wait in a short queue until the pose sources have moved past their
stamp (poses must be interpolated, so the next pose sample is needed); the queue is bounded,
so memory stays bounded whatever the log holds.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cvtstream.errors import CvtstreamError, MessageDecodeError
from cvtstream.sources.discovery import LogFile, expand_paths
from cvtstream.sources.logs import AnyLog, open_log
from cvtstream.sources.mcap_log import LogMessage
from cvtstream.sources.messages import POINT_CLOUD_SCHEMAS, MessageDecoder, decode_cloud
from cvtstream.sources.pose_files import PoseFile, read_pose_file
from cvtstream.sources.pose_messages import POSE_SCHEMAS, is_static_topic, samples_from_message
from cvtstream.sources.pose_samples import Sample
from cvtstream.sources.pose_source import (
    FromFile,
    NoPoses,
    PoseSource,
    TrackedSource,
    parse_pose_source,
)
from cvtstream.sources.pose_tracker import LookupStatus, PoseTracker
from cvtstream.sources.read_report import LogReport, ReadReport

log = logging.getLogger("cvtstream.sources")

#: Pose messages are read this far outside a requested time window, so that scans at its
#: edges can still be interpolated.
POSE_MARGIN_NS = 2_000_000_000


@dataclass(frozen=True)
class Scan:
    """One LiDAR sweep: where it came from, when, its points and the sensor's pose."""

    session: str
    log: str
    topic: str
    seq: int
    stamp_ns: int
    log_time_ns: int
    frame_id: str
    points: np.ndarray
    pose: np.ndarray | None
    pose_source: str | None = None

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])


def _has_pose_channel(mcap: AnyLog) -> bool:
    summary = mcap.summary
    assert summary is not None
    return any(
        summary.schemas[c.schema_id].name in POSE_SCHEMAS
        for c in summary.channels.values()
        if c.schema_id in summary.schemas
    )


class _LogScans:
    """Reads one log, yielding scans; fills its :class:`LogReport` as it goes."""

    def __init__(
        self,
        logfile: LogFile,
        report: LogReport,
        *,
        topic: str | None,
        start_ns: int | None,
        end_ns: int | None,
        poses: TrackedSource | PoseFile,
        world_frame: str | None,
        max_pending: int,
    ) -> None:
        self.logfile = logfile
        self.report = report
        self.topic = topic
        self.start_ns = start_ns
        self.end_ns = end_ns
        self.pose_file = poses if isinstance(poses, PoseFile) else None
        self.tracker = (
            None
            if isinstance(poses, PoseFile | NoPoses)
            else PoseTracker(poses, fixed_frame=world_frame)
        )
        self.max_pending = max_pending
        self.no_pose_reason = "poses not requested"
        self.pending: deque[Scan] = deque()  # decoded, waiting for their pose
        self.seq: Counter[str] = Counter()

    def _where(self, msg: LogMessage, seq: int | None = None) -> str:
        at = f" #{seq}" if seq is not None else ""
        return f"{self.logfile.path}: {msg.topic}{at} (log time {msg.log_time})"

    def __iter__(self) -> Iterator[Scan]:
        path = self.logfile.path
        try:
            mcap = open_log(path)
        except CvtstreamError as exc:
            self.report.error = str(exc).removeprefix(f"{path}: ")
            if self.report.echo:
                log.error(str(exc))
            return
        self.report.mode = mcap.mode
        refused = self._refuse_poses_by_order(mcap)
        if refused is not None:
            self.report.error = refused
            if self.report.echo:
                log.error("%s: %s", path, refused)
            return
        if self.tracker is not None and mcap.mode == "indexed" and not _has_pose_channel(mcap):
            # The index says no pose will ever come: do not hold scans back waiting for one.
            self.tracker = None
            self.no_pose_reason = "log has no pose source"
        decoder = MessageDecoder()
        margin = POSE_MARGIN_NS if self.tracker is not None else 0
        start = self._read_from(mcap, margin)
        end = None if self.end_ns is None else self.end_ns + margin
        try:
            if self.tracker is not None and start is not None:
                self._static_before(mcap, start, decoder)
            for msg in mcap.messages(start_ns=start, end_ns=end):
                self.report.messages += 1
                schema = msg.schema.name if msg.schema is not None else ""
                if schema in POINT_CLOUD_SCHEMAS:
                    self._on_cloud(msg, schema, decoder)
                elif self.tracker is not None and schema in POSE_SCHEMAS:
                    self._on_pose(msg, schema, decoder)
                else:
                    continue
                yield from self._drain(final=False)
            yield from self._drain(final=True)
        finally:
            self.report.damage = list(mcap.damage)
            for damage in mcap.damage if self.report.echo else []:
                log.warning("%s: %s", path, damage)
            worlds = {s.split("->")[0] for s in self.report.pose_sources if s.startswith("tf:")}
            if len(worlds) > 1:
                log.warning(
                    "%s: scan poses are in more than one world frame (%s): the tf tree's root "
                    "changed during the log; pass world_frame to choose one",
                    path,
                    ", ".join(sorted(w.removeprefix("tf:") for w in worlds)),
                )

    def _refuse_poses_by_order(self, mcap: AnyLog) -> str | None:
        """Why a pose file without times cannot serve this log, or None when it can.

        Such a file (plain KITTI) gives the n-th pose to the n-th scan. That is right only when
        the log holds the whole sequence: a log of frame 4501 alone would silently get frame
        0's pose. So each cloud topic must hold exactly as many scans as the file has poses.
        """
        pf = self.pose_file
        if pf is None or pf.by_index is None:
            return None
        summary = mcap.summary
        counts = None if summary is None or summary.statistics is None else (
            summary.statistics.channel_message_counts
        )  # fmt: skip
        fix = "use a pose file with times (KITTI with times, TUM or CSV), with its time offset"
        if summary is None or not counts:
            return (f"{pf.path} has poses without times, matched to scans by their order, and "
                    f"this log has no summary to count its scans by; {fix}")  # fmt: skip
        clouds = {
            c.topic: counts.get(c.id, 0)
            for c in summary.channels.values()
            if c.schema_id in summary.schemas
            and summary.schemas[c.schema_id].name in POINT_CLOUD_SCHEMAS
            and (self.topic is None or c.topic == self.topic)
        }
        wrong = {topic: n for topic, n in clouds.items() if n != len(pf.by_index)}
        if not wrong:
            return None
        held = ", ".join(f"{topic} {n}" for topic, n in sorted(wrong.items()))
        return (f"{pf.path} has {len(pf.by_index)} poses without times, matched to scans by "
                f"their order, but the log holds other numbers of scans ({held}), so which "
                f"pose is whose cannot be told; {fix}")  # fmt: skip

    def _static_before(self, mcap: AnyLog, start: int, decoder: MessageDecoder) -> None:
        """A window read from mid-log still needs the static transforms (base_link to the
        sensor) that recorders write once, at the start: read those first."""
        static = [t for t in (c.topic for c in mcap.topics().values()) if is_static_topic(t)]
        for msg in mcap.messages(topics=static, end_ns=start) if static else ():
            schema = msg.schema.name if msg.schema is not None else ""
            if schema in POSE_SCHEMAS:
                self._on_pose(msg, schema, decoder)

    def _read_from(self, mcap: AnyLog, margin: int) -> int | None:
        """Where reading starts so that ``seq`` still counts from the start of the log.

        Without a window, the start. With one, the first chunk holding anything in the pose
        margin before it, counting the scans of the chunks before (the summary has their
        numbers); a log whose chunks cannot be counted that way is read from the start.
        """
        if self.start_ns is None:
            return None
        spans = mcap.chunk_spans()
        if spans is None:
            return None
        want = self.start_ns - margin
        first = next((i for i, span in enumerate(spans) if span.end_ns >= want), len(spans))
        for span in spans[:first]:
            self.seq.update(span.messages)
        return spans[first].start_ns if first < len(spans) else want

    def _on_cloud(self, msg: LogMessage, schema: str, decoder: MessageDecoder) -> None:
        if self.topic is not None and msg.topic != self.topic:
            return
        seq = self.seq[msg.topic]
        self.seq[msg.topic] += 1
        if self.start_ns is not None and msg.log_time < self.start_ns:
            return
        if self.end_ns is not None and msg.log_time >= self.end_ns:
            return
        try:
            stamp, frame_id, decoded = decode_cloud(schema, decoder.decode(msg))
        except MessageDecodeError as exc:
            self.report.problem("bad point cloud", f"{self._where(msg, seq)}: {exc}")
            return
        self.report.nonfinite_points += decoded.dropped_nonfinite
        self.report.no_return_points += decoded.dropped_no_return
        self.pending.append(
            Scan(
                session=self.logfile.session,
                log=str(self.logfile.path),
                topic=msg.topic,
                seq=seq,
                stamp_ns=stamp,
                log_time_ns=msg.log_time,
                frame_id=frame_id,
                points=decoded.points,
                pose=None,
            )
        )

    def _on_pose(self, msg: LogMessage, schema: str, decoder: MessageDecoder) -> None:
        assert self.tracker is not None
        try:
            samples = samples_from_message(schema, msg.topic, decoder.decode(msg))
        except MessageDecodeError as exc:
            self.report.problem("bad pose message", f"{self._where(msg)}: {exc}")
            return
        for sample in samples:
            self.tracker.add(sample)

    def _pose_for(self, cloud: Scan, final: bool) -> tuple[bool, np.ndarray | None, str | None]:
        """(ready, pose, source or reason). Not ready means: wait for more pose messages."""
        if self.pose_file is not None:
            pf = self.pose_file
            if pf.by_index is not None:
                if cloud.seq < len(pf.by_index):
                    return True, pf.by_index[cloud.seq], str(FromFile(pf.path, prefixed=True))
                return True, None, "scan index past the end of the pose file"
            assert pf.trajectory is not None
            pose = pf.trajectory.at(cloud.stamp_ns)
            if pose is None:
                return True, None, "outside the pose file's time span"
            return True, pose, str(FromFile(pf.path, prefixed=True))
        if self.tracker is None:
            return True, None, self.no_pose_reason
        result = self.tracker.lookup(cloud.frame_id, cloud.stamp_ns, final=final)
        if result.status is LookupStatus.WAIT:
            return False, None, None
        if result.status is LookupStatus.READY:
            return True, result.matrix, result.source
        return True, None, result.reason or "no pose"

    def _drain(self, final: bool) -> Iterator[Scan]:
        while self.pending:
            cloud = self.pending[0]
            force = final or len(self.pending) > self.max_pending
            ready, pose, note = self._pose_for(cloud, force)
            if not ready:
                break
            self.pending.popleft()
            if pose is None:
                self.report.without_pose[note or "no pose"] += 1
            else:
                self.report.pose_sources[note or "?"] += 1
            self.report.scans += 1
            yield cloud if pose is None else replace(cloud, pose=pose, pose_source=note)
        if self.tracker is not None and self.pending:
            self.tracker.prune(min(c.stamp_ns for c in self.pending) - POSE_MARGIN_NS)


class ScanReader(Iterator[Scan]):
    """Stream the scans of MCAP logs named by files, folders or globs.

    ``start_ns``/``end_ns`` bound the log time (start inclusive, end exclusive). ``poses`` is a
    pose source (:mod:`~cvtstream.sources.pose_source`, or the string naming one: ``"auto"``,
    tf then pose topics then NavSatFix, ``"tf"``, ``"topic:/name"``, ``"navsatfix:/name"``,
    ``"none"``), or a pose file (KITTI, TUM, CSV) whose times are shifted by
    ``pose_time_offset_ns``. ``world_frame`` fixes the tf frame poses are expressed in
    (default: the root of the tf tree). A log that cannot be read is reported in ``report``
    and skipped: the rest is still read. Problems are also logged as they are found, unless
    ``quiet`` (for callers that list ``report`` at the end, as indexing does).
    """

    def __init__(
        self,
        paths: Iterable[str | Path] | str | Path,
        *,
        topic: str | None = None,
        session: str | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
        poses: PoseSource | str | Path | PoseFile = "auto",
        pose_time_offset_ns: int = 0,
        world_frame: str | None = None,
        max_pending: int = 16,
        quiet: bool = False,
    ) -> None:
        logs, missing = expand_paths(paths if not isinstance(paths, str | Path) else [paths])
        self.report = ReadReport(missing=[str(e) for e in missing])
        self._quiet = quiet
        for error in missing if not quiet else []:
            log.error(str(error))
        source = poses if isinstance(poses, PoseFile) else parse_pose_source(poses)
        pose_spec = (
            read_pose_file(source.path, time_offset_ns=pose_time_offset_ns)
            if isinstance(source, FromFile)
            else source
        )
        self._iter = self._scans(
            logs, topic, session, start_ns, end_ns, pose_spec, world_frame, max_pending
        )

    def _scans(
        self,
        logs: list[LogFile],
        topic: str | None,
        session: str | None,
        start_ns: int | None,
        end_ns: int | None,
        poses: TrackedSource | PoseFile,
        world_frame: str | None,
        max_pending: int,
    ) -> Iterator[Scan]:
        for logfile in logs:
            if session is not None:
                logfile = LogFile(logfile.path, session)
            report = LogReport(
                path=str(logfile.path), session=logfile.session, echo=not self._quiet
            )
            self.report.logs.append(report)
            yield from _LogScans(
                logfile,
                report,
                topic=topic,
                start_ns=start_ns,
                end_ns=end_ns,
                poses=poses,
                world_frame=world_frame,
                max_pending=max_pending,
            )

    def __next__(self) -> Scan:
        return next(self._iter)


#: The reading entry point: ``read_scans(paths, topic=..., poses=...)`` is a :class:`ScanReader`.
read_scans = ScanReader


def iter_pose_samples(path: str | Path) -> Iterator[Sample]:
    """Every pose sample (tf edges, pose topics, fixes) of one log, in reading order.

    For logs without point clouds (a robot's localisation log) and for ground truth kept
    apart from the LiDAR logs; feed them to a :class:`PoseTracker` to look poses up.
    """
    mcap = open_log(path)
    decoder = MessageDecoder()
    for msg in mcap.messages():
        schema = msg.schema.name if msg.schema is not None else ""
        if schema not in POSE_SCHEMAS:
            continue
        try:
            yield from samples_from_message(schema, msg.topic, decoder.decode(msg))
        except MessageDecodeError as exc:
            log.warning("%s: %s (log time %s): %s", path, msg.topic, msg.log_time, exc)
    for damage in mcap.damage:
        log.warning("%s: %s", path, damage)


__all__ = [
    "Scan",
    "ScanReader",
    "iter_pose_samples",
    "read_scans",
]

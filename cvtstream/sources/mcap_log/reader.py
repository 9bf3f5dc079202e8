"""McapLog: one MCAP file opened, its strategy chosen (indexed or stream), its messages read."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

from mcap.records import Channel

from cvtstream.errors import NotMcapError, SourceError
from cvtstream.sources.mcap_log.damage import Damage, DamageLog
from cvtstream.sources.mcap_log.indexed import indexed_messages
from cvtstream.sources.mcap_log.records import MAGIC, MAX_RECORD_BYTES, LogMessage
from cvtstream.sources.mcap_log.stream import StreamScan
from cvtstream.sources.mcap_log.summary import ChunkSpan, check_summary, chunk_spans

__all__ = ["McapLog"]


class McapLog:
    """One MCAP file, read with bounded memory whatever state it is in.

    ``damage`` fills while ``messages()`` runs; ``mode`` says which strategy was used.
    """

    def __init__(self, path: str | Path, *, max_record_bytes: int = MAX_RECORD_BYTES) -> None:
        self.path = Path(path)
        self.max_record_bytes = max_record_bytes
        if self.path.is_dir():
            raise NotMcapError(self.path, "is a directory, not an MCAP file")
        try:
            self.size = self.path.stat().st_size
            with self.path.open("rb") as f:
                head = f.read(len(MAGIC))
        except OSError as exc:
            raise SourceError(self.path, f"cannot read: {exc.strerror or exc}") from exc
        if self.size == 0:
            raise NotMcapError(self.path, "empty file (0 bytes)")
        if head != MAGIC:
            raise NotMcapError(
                self.path, f"not an MCAP file (starts with {head[:8]!r}, expected MCAP magic)"
            )
        self.damage: list[Damage] = []
        self.summary_check = check_summary(self.path, self.size, max_record_bytes)
        self.summary = self.summary_check.summary
        #: Why the summary is not used (informational: a log may simply have none).
        self.summary_problem = self.summary_check.problem
        self.mode = "indexed" if self.summary_check.indexable else "stream"

    def topics(self) -> dict[int, Channel]:
        """Channels known from the summary (empty for logs without one)."""
        return dict(self.summary.channels) if self.summary else {}

    def chunk_spans(self) -> list[ChunkSpan] | None:
        """The chunks in log-time order with their message counts per topic, from the summary
        alone (message index lengths give the counts; nothing is decompressed).

        None when that cannot be trusted: no usable summary, a chunk without message indexes,
        or chunks that overlap in time (then a time range is not a chunk range).
        """
        if self.mode != "indexed" or self.summary is None:
            return None
        return chunk_spans(self.summary)

    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[LogMessage]:
        """Messages with ``start_ns <= log_time < end_ns`` on ``topics`` (all when None).

        Indexed logs come in log-time order; stream-read logs in file order, each chunk's
        messages sorted by log time.
        """
        check = self.summary_check
        self.damage = [check.damage] if check.damage else []
        if self.mode == "indexed":
            self.damage.extend(check.header_damage)
        damage = DamageLog(self.damage)
        wanted = set(topics) if topics is not None else None
        if self.mode == "indexed":
            assert self.summary is not None
            source = indexed_messages(
                self.path, self.summary, wanted, start_ns, end_ns, self.max_record_bytes, damage
            )
        else:
            scan = StreamScan(
                self.path,
                self.size,
                self.max_record_bytes,
                damage,
                footer_missing=check.footer_missing,
            )
            source = scan.messages()
        for msg in source:
            if wanted is not None and msg.channel.topic not in wanted:
                continue
            if start_ns is not None and msg.log_time < start_ns:
                continue
            if end_ns is not None and msg.log_time >= end_ns:
                continue
            yield msg
        damage.close()

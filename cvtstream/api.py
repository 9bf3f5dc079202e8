"""The Python query API: an index folder as an object to read, search and grow.

``Index.open(path)`` reads nothing but the folder's identity; the model that embeds queries
is the one the index was made with (from its parts' metadata), loaded on the first search
that needs it, and the search index beside the table is brought up to date as
``cvtstream match`` does. Every answer is a pyarrow table, as the files on disk are::

    from cvtstream import Index, read_scans
    index = Index.open("index/")
    scan = next(iter(read_scans("drive.mcap")))
    hits = index.search(scan, top_k=5, exclude=[scan.session])

Descriptors another method made become an index of their own, compared with CVTNet's in the
same report (``cvtstream import`` does the same)::

    mine = Index.create("mine/")
    mine.add_descriptors("ours.parquet", model="ours", distance="cosine")
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds

from cvtstream.choices import DEFAULT_TOP_K
from cvtstream.errors import ConfigError, InvalidArgumentError, SourceError
from cvtstream.store.index_dir import IndexDir

if TYPE_CHECKING:
    from cvtstream.descriptors import Embedding
    from cvtstream.pipeline.index import IndexResult
    from cvtstream.retrieval.fleet_index import FleetIndex
    from cvtstream.store.importer import Distance, ImportResult

__all__ = ["Index"]

#: The columns of :meth:`Index.search`'s answer besides the pose.
POSE_COLUMNS = ["x", "y", "z", "qx", "qy", "qz", "qw"]


class Index:
    """One descriptor index folder (what ``cvtstream index`` writes)."""

    def __init__(self, root: Path, *, backend: str = "auto") -> None:
        self.root = root
        self.backend = backend
        self._store = IndexDir(root)
        self._embedding: tuple[Embedding, int] | None = None

    def __repr__(self) -> str:
        """Which index this is and how big, at a glance in a notebook: read from index.json
        and the part files' footers, never the table itself."""
        import pyarrow.parquet as pq

        made = self.identity.get("descriptor") or {}
        model = made.get("model") or "no model yet"
        try:
            parts = self._store.sessions()
        except SourceError:  # created, nothing added yet
            parts = {}
        try:
            scans: int | str = sum(pq.read_metadata(p).num_rows for ps in parts.values()
                                   for p in ps)  # fmt: skip
        except (OSError, pa.ArrowException):  # a damaged part: the repr still answers
            scans = "?"
        dim = f", dim={made['dim']}" if made.get("dim") else ""
        return (f"Index({str(self.root)!r}, model={model!r}{dim}, sessions={len(parts)}, "
                f"scans={scans})")  # fmt: skip

    @classmethod
    def open(cls, path: str | Path, *, backend: str = "auto") -> Index:
        """The index at ``path``; ``backend`` runs the model for queries given as points."""
        root = Path(path)
        if IndexDir(root).identity() is None or not (root / "descriptors").is_dir():
            raise SourceError(root, "not a descriptor index (no index.json or descriptors/)")
        return cls(root, backend=backend)

    @classmethod
    def create(cls, path: str | Path, *, backend: str = "auto") -> Index:
        """The index at ``path`` to fill with :meth:`add_descriptors` (created on the first
        add; an index already there is grown, as ``cvtstream import`` grows it)."""
        root = Path(path)
        if root.exists() and not root.is_dir():
            raise SourceError(root, "not a folder: an index is a folder")
        return cls(root, backend=backend)

    def add_descriptors(
        self,
        descriptors: pa.Table | str | Path,
        *,
        model: str,
        distance: Distance = "l2",
    ) -> ImportResult:
        """Import another method's descriptors: a Parquet file or a table with ``session``,
        ``seq``, ``stamp_ns``, ``x``, ``y``, ``z``, ``descriptor`` (a fixed-size list, or lists
        of one length, of floats) and optionally ``qx qy qz qw``, ``log`` and ``topic``.
        ``distance`` "cosine" L2-normalises them (squared L2 then ranks as cosine). A session
        imported again is replaced; an index of another model is refused."""
        from cvtstream.store.importer import import_descriptors

        return import_descriptors(descriptors, self.root, model=model, distance=distance)

    @property
    def identity(self) -> dict[str, Any]:
        """What the table holds: descriptor model, projection, schema (``index.json``)."""
        return self._store.identity() or {}

    @property
    def sessions(self) -> list[str]:
        """The session names, in name order."""
        return list(self._store.sessions())

    def table(self, columns: Sequence[str] | None = None) -> pa.Table:
        """The whole table (``columns`` only, when given), sessions in name order."""
        parts = [str(p) for ps in self._store.sessions().values() for p in ps]
        if not parts:
            raise SourceError(self.root, "the descriptor index holds no sessions yet")
        return ds.dataset(parts, format="parquet").to_table(
            columns=None if columns is None else list(columns)
        )

    def add(self, logs: Iterable[str | Path], **options: Any) -> IndexResult:
        """Index ``logs`` into this folder with the index's own model and projection, exactly
        once (finished units are skipped, as ``cvtstream index`` skips them). ``options`` go
        to :func:`cvtstream.pipeline.index_logs` (``topic``, ``session``, ``engine``...)."""
        from cvtstream.indexing.spec import IndexSpec
        from cvtstream.pipeline import index_logs

        return index_logs(list(logs), self.root, IndexSpec.of_index(self.root, self.backend),
                          **options)  # fmt: skip

    def embed(self, x: Any) -> np.ndarray:
        """Descriptors [N, dim] of ``x`` (see :meth:`search`), with the index's model."""
        return self._query(x)[0]

    def search(
        self,
        x: Any,
        *,
        top_k: int = DEFAULT_TOP_K,
        sessions: Sequence[str] | None = None,
        exclude: Sequence[str] | None = None,
    ) -> pa.Table:
        """The ``top_k`` nearest rows (squared L2, exact) of each query in ``x``.

        ``x``: a :class:`~cvtstream.sources.scans.Scan` or a list of them, a point cloud
        ``[N, 3+]`` or a list of them (embedded by the index's own model), or descriptors
        ``[dim]`` / ``[M, dim]``. ``sessions`` (names or globs) limits the database,
        ``exclude`` removes sessions from it. Ranked as ``match`` ranks (Scan Context: ring-key
        candidates by its column-shift distance). One row per hit: ``query`` (position in
        ``x``), ``rank``, ``session``, ``topic``, ``seq``, ``stamp_ns``, the pose ``x .. qw``
        (null without one), ``distance`` and ``yaw_deg`` (the query's heading relative to the
        hit, from the yaw signatures, null for CVTNet descriptor queries; Scan Context's best
        shift).
        """
        from cvtstream.retrieval.fleet_index import FleetIndex
        from cvtstream.retrieval.matching import nearest, select
        from cvtstream.retrieval.yaw import match_yaw, spectra

        if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
            raise InvalidArgumentError(f"top_k must be a positive integer, not {top_k!r}")
        fleet = FleetIndex.open(self.root)
        names = select(fleet.names, list(sessions), str(self.root)) if sessions else fleet.names
        dropped = set(select(fleet.names, list(exclude), str(self.root))) if exclude else set()
        names = [n for n in names if n not in dropped]
        if not names:
            raise ConfigError(f"{self.root}: no session left to search")
        descriptors, signatures = self._query(x)
        if descriptors.shape[1] != fleet.dim:
            raise InvalidArgumentError(
                f"descriptors of dimension {descriptors.shape[1]} given; {self.root} holds "
                f"{fleet.dim}"
            )
        found, shifted = nearest(fleet, descriptors, top_k, fleet.ranges(names))
        yaw = np.full(found.ids.shape, np.nan, dtype=np.float32) if shifted is None else shifted
        shape = fleet.signature_shape
        if shifted is None and signatures is not None and fleet.signatures is not None \
                and shape is not None:  # fmt: skip
            grids = signatures.reshape(len(signatures), *shape)  # rows are stored flat
            yaw = match_yaw(spectra(grids), fleet.signatures, found.ids)
        return self._rows(fleet, found.ids, found.distance, yaw)

    # ----------------------------------------------------------------- inside
    def _query(self, x: Any) -> tuple[np.ndarray, np.ndarray | None]:
        """(descriptors [Q, dim] float32, yaw signatures [Q, R, C] or None) of a query."""
        from cvtstream.sources.scans import Scan

        made = self.identity.get("descriptor") or {}
        embeds = not made.get("imported")  # imported: every array is descriptors
        if isinstance(x, Scan) or (embeds and isinstance(x, np.ndarray) and x.ndim == 2
                                   and x.shape[1] < 16):  # fmt: skip
            x = [x]
        if isinstance(x, np.ndarray):
            arr = np.asarray(x, dtype=np.float32)
            if arr.ndim == 1:
                arr = arr[None]
            if arr.ndim != 2 or not np.isfinite(arr).all():
                raise InvalidArgumentError(
                    f"descriptors must be a finite [dim] or [M, dim] array, not shape {arr.shape}"
                )
            if made.get("distance") == "cosine":
                from cvtstream.store.importer import normalise

                try:  # as the index's rows were on import
                    arr = normalise(arr)
                except ValueError as exc:
                    raise InvalidArgumentError(str(exc)) from None
            return np.ascontiguousarray(arr), None
        clouds = [_points(item) for item in x]
        if not clouds:
            raise InvalidArgumentError("nothing to search for: no scans given")
        embedding, batch_size = self._model()
        out, sigs = [], []
        for start in range(0, len(clouds), batch_size):
            descriptors, signatures = embedding.embed_with_signatures(
                clouds[start : start + batch_size]
            )
            out.append(descriptors)
            sigs.append(signatures)
        return np.ascontiguousarray(np.concatenate(out), dtype=np.float32), np.concatenate(sigs)

    def _model(self) -> tuple[Embedding, int]:
        """The index's own descriptor, loaded once, and how many scans it embeds at a time."""
        if self._embedding is None:
            from cvtstream.indexing.spec import IndexSpec

            spec = IndexSpec.of_index(self.root, self.backend)
            self._embedding = spec.load(), spec.batch_size
        return self._embedding

    def _rows(
        self, fleet: FleetIndex, ids: np.ndarray, distance: np.ndarray, yaw: np.ndarray
    ) -> pa.Table:
        from cvtstream.store.descriptors import read_session

        query, rank = np.nonzero(ids >= 0)
        hit = ids[query, rank]
        which = fleet.session_of(hit)
        parts = self._store.sessions()
        wanted = ["topic", "seq", *POSE_COLUMNS]
        topic = np.empty(len(hit), dtype=object)
        pose = np.full((len(hit), 7), np.nan)
        for s in np.unique(which):
            name = fleet.sessions[s].name
            rows = read_session(parts[name], wanted)  # in time order, as the search index
            mine = np.nonzero(which == s)[0]
            local = hit[mine] - fleet.sessions[s].start
            topic[mine] = np.asarray(rows.column("topic").to_pylist(), dtype=object)[local]
            for c, column in enumerate(POSE_COLUMNS):
                values = rows.column(column).to_numpy(zero_copy_only=False).astype(np.float64)
                pose[mine, c] = values[local]
        has = np.isfinite(pose).all(axis=1)
        columns: dict[str, Any] = {
            "query": pa.array(query, pa.int64()),
            "rank": pa.array(rank, pa.int32()),
            "session": pa.array([fleet.sessions[s].name for s in which], pa.string()),
            "topic": pa.array(topic.tolist(), pa.string()),
            "seq": pa.array(fleet.rows["seq"][hit], pa.int64()),
            "stamp_ns": pa.array(fleet.rows["stamp_ns"][hit], pa.int64()),
        }
        for c, column in enumerate(POSE_COLUMNS):
            columns[column] = pa.array(pose[:, c], pa.float64(), mask=~has)
        columns["distance"] = pa.array(distance[query, rank], pa.float32())
        angle = yaw[query, rank]
        columns["yaw_deg"] = pa.array(angle, pa.float32(), mask=~np.isfinite(angle))
        return pa.table(columns)


def _points(item: Any) -> np.ndarray:
    from cvtstream.sources.scans import Scan

    points = item.points if isinstance(item, Scan) else np.asarray(item, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidArgumentError(
            f"a point cloud must be an [N, 3+] array (x, y, z[, intensity]), not shape "
            f"{points.shape}"
        )
    return np.asarray(points, dtype=np.float32)

"""Projection: LiDAR points to CVTNet's multi-layer range view (RIV) and bird's-eye view (BEV).

CVTNet's input is ``[C, H, W]`` float32: RIV channels (range in metres, one channel per range
band, optionally preceded by one for all points), then BEV channels (height above the ground,
one per height band, optionally preceded by one for all heights). Both views share the column
``u = floor(0.5 * (1 - atan2(y, x) / pi) * W)``, so a yaw turn by ``k * 360 / W`` degrees is a
circular shift by ``k`` columns of every channel; that alignment is what CVTNet's cross-view
attention relies on.

Official compatibility. The ``official-nclt`` preset and :func:`project` reproduce the authors'
released ``tools/gen_ri_bev.py`` bit for bit (the fixtures in ``shared/reference/projection`` are
its output). That needs the released float64 arithmetic, operation by operation: range
``sqrt((x*x + y*y) + z*z)``, RIV row ``floor((1 - (asin(z/d) - fov_down) / fov) * H)``, BEV row
``floor(d * cos(asin(z/d)) / max_range * H)`` (not ``hypot(x, y)``: the floors can differ; the
BEV row is taken from ``hypot`` first and redone the released way wherever it lies within 1e-9
rows of a border, 10^4 times the largest difference), values cast to float32 only at the end.
Band bounds are strict and a point exactly on an inner edge belongs to no band. Collisions keep
the nearest point (RIV) and the highest point (BEV); the stored value is the one compared, so
that is a plain min/max per pixel and no sort is needed.

The released FOV, and why it is a mirror image. The released configuration says fov_up 30.67,
fov_down -10.67: the Velodyne HDL-32E's datasheet FOV (+10.67 / -30.67) upside down. NCLT
stores its scans in a z-down frame and the released reader negates z (only z, so the scene is
also mirrored left to right) but keeps these numbers. On NCLT itself they fit the data: on the
NCLT fixture scan, seen from 1.05 m above the frame origin, the lasers sit at +30.6 (laser 0)
down to -10.9 degrees (laser 31), each within 0.05 degrees, i.e. after the flip the beams fan
out like an upside-down HDL-32E, and the released image fills rows 0-27 (elevations are taken
from the frame origin, not the sensor, so rows 28-31 stay empty). On a sensor mounted upright
with z up (KITTI's HDL-64E, every sensor preset here) the same numbers are the sensor's mirror
image: the rows meant for +10.67..+30.67 degrees stay empty and every beam below -10.67 degrees
is clamped into the last row (45 % of a KITTI scan lands in row 31, rows 0-19 stay empty). The
published weights were trained on exactly these images, so ``official-nclt`` keeps them. The
sensor-correct presets (``hdl32e``, ``hdl64e``, ``vlp16``, ``os1-64``, ``os1-128``,
``hesai-xt32``, ``hesai-pandar64``) fix it: datasheet FOV for an upright mount, z up, positive
up, so every beam gets its own rows (``hdl32e`` is for an upright HDL-32E, not for NCLT as the
released reader delivers it). They are for models trained on such images, not for the released
weights.

Speed. The work is a few dozen elementwise passes and two scatters per view. Points go through
in chunks of :data:`CHUNK_POINTS` so the float64 temporaries stay in the CPU cache, every pass
writes into preallocated buffers, trigonometry is computed once per point (the released script
recomputes it in 16 projection calls), and all layers of a view are filled by one
``np.minimum.at`` / ``np.maximum.at`` into a flat ``[B * C * H * W]`` buffer in which points
outside every band go to one spare slot at the end. :func:`project_batch` shares that buffer
across the batch.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Final

import numpy as np
import numpy.typing as npt
from pydantic import Field, model_validator
from pydantic_core import PydanticCustomError

from cvtstream.config import Settings, pick
from cvtstream.config import load_presets as config_presets
from cvtstream.errors import ConfigError, InvalidArgumentError

__all__ = [
    "CHUNK_POINTS",
    "PresetGuess",
    "ProjectionConfig",
    "guess_log_preset",
    "guess_preset",
    "load_presets",
    "preset",
    "project",
    "project_batch",
    "scan_context",
]

CHUNK_POINTS: Final = 32768
"""Points per pass: the float64 temporaries (10 x 256 KiB) stay in cache; a 30k scan is one pass."""

RIV_EMPTY: Final = -1.0
"""Value of a RIV pixel no point fell into (the released value)."""
BEV_EMPTY: Final = 0.0
"""Value of a BEV pixel no point fell into (the released value)."""

_PRESET_FILE: Final = "projection.yaml"
_FLOAT_DTYPES: Final = (np.dtype(np.float32), np.dtype(np.float64))


class ProjectionConfig(Settings):
    """How a cloud becomes RIV and BEV images; frozen, so it can key caches and be shared.

    Invalid settings raise :class:`~cvtstream.errors.ConfigError` naming the field. No field
    exists for the released quirk: it is fully expressed by the fov values (the mirror image,
    see the module docstring) and ``bev_height_offset`` (the released hard-coded 2).
    """

    what: ClassVar[str] = "projection config"

    fov_up_deg: float = Field(
        ge=-90.0,
        le=90.0,
        description="Elevation (degrees, z up, positive up) mapped to the top edge of row 0.",
    )
    fov_down_deg: float = Field(
        ge=-90.0,
        le=90.0,
        description="Elevation mapped to the bottom edge of the last row; below fov_up_deg.",
    )
    height: int = Field(
        default=32,
        strict=True,
        gt=0,
        description="Rows; the released network needs 32 (64 for its KITTI variant).",
    )
    width: int = Field(
        default=900,
        strict=True,
        gt=0,
        description="Columns, shared by RIV and BEV; 900 for the released network.",
    )
    range_bands: tuple[float, ...] = Field(
        description="RIV layer edges in metres (3-D range d): layer k keeps e[k] < d < e[k+1].",
    )
    height_bands: tuple[float, ...] = Field(
        description="BEV layer edges in metres (z): layer k keeps e[k] < z < e[k+1].",
    )
    max_range: float = Field(
        gt=0.0,
        description="The all-points RIV layer keeps 0 < d < max_range; every BEV layer needs "
        "d < max_range; BEV rows are d*cos(elevation) / max_range * height.",
    )
    bev_height_offset: float = Field(
        default=2.0,
        description="BEV value = z + offset, i.e. height above the ground for a sensor this high "
        "(the released code hard-codes 2).",
    )
    include_all_layers: bool = Field(
        default=True,
        strict=True,
        description="Prepend the all-ranges RIV channel and the all-heights BEV channel.",
    )

    @model_validator(mode="after")
    def _check(self) -> ProjectionConfig:
        if self.fov_up_deg <= self.fov_down_deg:
            raise PydanticCustomError(
                "fov_order",
                "fov_up_deg ({up}) must be above fov_down_deg ({down})",
                {"up": self.fov_up_deg, "down": self.fov_down_deg},
            )
        _check_edges("range_bands", self.range_bands)
        _check_edges("height_bands", self.height_bands)
        if self.range_bands[0] < 0:
            raise PydanticCustomError(
                "bands",
                "range_bands must start at 0 or above, got {first}",
                {"first": self.range_bands[0]},
            )
        return self

    @property
    def riv_channels(self) -> int:
        """RIV channels: one per range band, plus the all-points one when included."""
        return len(self.range_bands) - 1 + int(self.include_all_layers)

    @property
    def bev_channels(self) -> int:
        """BEV channels: one per height band, plus the all-heights one when included."""
        return len(self.height_bands) - 1 + int(self.include_all_layers)

    @property
    def channels(self) -> int:
        """Total channels C of the ``[C, H, W]`` image (10 for the official preset)."""
        return self.riv_channels + self.bev_channels

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, H, W)`` of one projected scan."""
        return (self.channels, self.height, self.width)

    @classmethod
    def for_sensor(
        cls,
        *,
        fov_up_deg: float,
        fov_down_deg: float,
        beams: int,
        max_range: float = 60.0,
        sensor_height: float = 1.75,
        height: int = 32,
        width: int = 900,
        include_all_layers: bool = True,
    ) -> ProjectionConfig:
        """A sensor-correct config for any spinning LiDAR, by one rule (so sensors compare).

        - Rows: ``height`` stays 32 whatever ``beams`` is, because the released network's conv
          stack reduces exactly 32 rows to one (64 for its KITTI variant). Each row covers
          ``(fov_up_deg - fov_down_deg) / height`` degrees, with the FOV from the sensor
          datasheet in a z-up frame, positive up. With fewer beams than rows each beam gets
          its own row and rows between beams stay empty; with more, about ``beams / height``
          beams share a row and the nearest point wins.
        - Range bands: 4 equal bands from 0 to ``max_range`` (60 m gives the released
          ``[0, 15, 30, 45, 60]``).
        - Height bands, from the sensor height h (ground at z = -h): ``[-h - 1.25, -h + 0.25,
          0, 1.5, 5]``: below and at the ground, ground to sensor, up to 1.5 m above the sensor,
          up to 5 m above it. With the default h = 1.75 (KITTI's roof mount is 1.73 m) this is
          exactly the paper's KITTI bands ``[-3, -1.5, 0, 1.5, 5]``.
        - ``bev_height_offset`` = h, so a BEV value is the height above the ground, which is
          what the released hard-coded 2 stands for.

        ``beams`` does not change the image size; it is checked and documents the sensor.
        """
        if isinstance(beams, bool) or not isinstance(beams, int) or beams < 1:
            raise ConfigError(f"beams must be a positive whole number, got {beams!r}")
        if not math.isfinite(max_range) or max_range <= 0:
            raise ConfigError(f"max_range must be a positive number of metres, got {max_range!r}")
        if not math.isfinite(sensor_height) or sensor_height <= 0.25:
            raise ConfigError(
                f"sensor_height must be above 0.25 m (room for the ground band): {sensor_height!r}"
            )
        step = max_range / 4.0
        h = float(sensor_height)
        return cls(
            fov_up_deg=fov_up_deg,
            fov_down_deg=fov_down_deg,
            height=height,
            width=width,
            range_bands=(0.0, step, 2.0 * step, 3.0 * step, float(max_range)),
            height_bands=(-h - 1.25, -h + 0.25, 0.0, 1.5, 5.0),
            max_range=max_range,
            bev_height_offset=h,
            include_all_layers=include_all_layers,
        )


def _check_edges(name: str, edges: tuple[float, ...]) -> None:
    """Band edges must make at least one band and increase strictly (else layers overlap)."""
    if len(edges) < 2:
        raise PydanticCustomError(
            "bands",
            "{name} needs at least 2 edges (one band), got {n}",
            {"name": name, "n": len(edges)},
        )
    for lo, hi in itertools.pairwise(edges):
        if not lo < hi:
            raise PydanticCustomError(
                "bands",
                "{name} must increase strictly, but {lo} is followed by {hi}",
                {"name": name, "lo": lo, "hi": hi},
            )


def load_presets() -> dict[str, ProjectionConfig]:
    """Every preset shipped in ``cvtstream/presets/projection.yaml``, by name (a fresh dict)."""
    return dict(_presets())


@functools.cache
def _presets() -> dict[str, ProjectionConfig]:
    """Parsed once per process; configs are frozen, so sharing them is safe."""
    return config_presets(_PRESET_FILE, ProjectionConfig)


def preset(name: str) -> ProjectionConfig:
    """The named preset; an unknown name is a ConfigError that lists the known ones."""
    return pick(_presets(), name, "projection preset")


#: Presets ``guess_preset`` never picks: official-nclt is the released configuration, kept for
#: the released weights (its FOV is upside down for an upright sensor), not a sensor's.
_NOT_GUESSED: Final = ("official-nclt",)
#: A guess further than this (sum of both FOV edges' misses, degrees) is refused.
GUESS_TOLERANCE_DEG: Final = 6.0


@dataclass(frozen=True)
class PresetGuess:
    """The preset that fits measured clouds, and what was measured."""

    name: str
    fov_up_deg: float
    fov_down_deg: float
    miss_deg: float  # |up - preset up| + |down - preset down|
    scans: int = 0  # how many clouds were measured

    @property
    def note(self) -> str:
        return (
            f"preset auto: {self.name} (measured elevation {self.fov_up_deg:+.1f} to "
            f"{self.fov_down_deg:+.1f} deg, {self.miss_deg:.1f} deg from the preset)"
        )


def guess_preset(clouds: Sequence[np.ndarray]) -> PresetGuess:
    """The sensor preset whose vertical FOV fits the clouds' best.

    The beams' elevation range is measured from points 3 m to 60 m out (near points spread
    past the beam angles when the sensor is not at the frame origin), as the 0.1 and 99.9 %
    quantiles, and compared with each preset's FOV edges. Presets that project alike (os1-64
    and os1-128) tie, and the first name is taken. Raises :class:`ConfigError` when no preset
    comes within :data:`GUESS_TOLERANCE_DEG`.
    """
    angles = []
    for cloud in clouds:
        xyz = np.asarray(cloud, dtype=np.float64)[:, :3]
        flat = np.hypot(xyz[:, 0], xyz[:, 1])
        keep = (flat > 1.0) & (flat < 60.0)
        angles.append(np.degrees(np.arctan2(xyz[keep, 2], flat[keep])))
    elevation = np.concatenate(angles) if angles else np.zeros(0)
    if elevation.size < 1000:
        raise ConfigError(f"preset auto: {elevation.size} points between 3 and 60 m are too few "
                          "to tell the sensor; pass --preset")  # fmt: skip
    up, down = (float(v) for v in np.quantile(elevation, [0.999, 0.001]))
    scored = sorted(
        (abs(up - c.fov_up_deg) + abs(down - c.fov_down_deg), name)
        for name, c in _presets().items()
        if name not in _NOT_GUESSED
    )
    miss, name = scored[0]
    if miss > GUESS_TOLERANCE_DEG:
        raise ConfigError(
            f"preset auto: no preset fits the measured elevation {up:+.1f} to {down:+.1f} deg "
            f"(nearest {name}, {miss:.1f} deg off); pass --preset, or add one to the presets"
        )
    return PresetGuess(name, up, down, miss, len(clouds))


#: Scans :func:`guess_log_preset` measures: enough points, and quick.
GUESS_SCANS: Final = 5


def guess_log_preset(log: str | Path, topic: str | None = None) -> PresetGuess:
    """:func:`guess_preset` on the first :data:`GUESS_SCANS` scans of ``log``; the
    ConfigError names the log."""
    from cvtstream.sources.scans import read_scans

    reader = read_scans([log], topic=topic, poses="none", quiet=True)
    clouds = [scan.points for scan in itertools.islice(reader, GUESS_SCANS)]
    try:
        return guess_preset(clouds)
    except ConfigError as exc:
        raise ConfigError(f"{log}: {exc}") from exc


def _resolve(config: ProjectionConfig | str) -> ProjectionConfig:
    if isinstance(config, ProjectionConfig):
        return config
    if isinstance(config, str):
        return preset(config)
    raise InvalidArgumentError(
        f"config must be a ProjectionConfig or a preset name, got {type(config).__name__}"
    )


@dataclass(frozen=True)
class _Plan:
    """A config's constants in the exact float64 form the released arithmetic uses."""

    height: int
    width: int
    hw: int
    col_scale: float
    fov_down: float
    fov: float
    max_range: float
    offset: float
    riv_lo: float
    riv_hi: float
    riv_inner: tuple[float, ...]
    bev_lo: float
    bev_hi: float
    bev_inner: tuple[float, ...]
    include_all: bool
    riv_all_from_bands: bool
    riv_channels: int
    channels: int


@functools.lru_cache(maxsize=64)
def _plan(config: ProjectionConfig) -> _Plan:
    # Released: fov_x = fov_x_deg / 180.0 * pi, fov = |fov_down| + |fov_up|, row term
    # (pitch + |fov_down|) / fov. For fov_down <= 0 <= fov_up, fov_up - fov_down and
    # pitch - fov_down are the same floats; for a FOV wholly above or below the horizon the
    # signed form is the correct one (the abs form would fold it).
    fov_up = config.fov_up_deg / 180.0 * math.pi
    fov_down = config.fov_down_deg / 180.0 * math.pi
    w = config.width
    h = config.height
    return _Plan(
        height=h,
        width=w,
        hw=h * w,
        # 0.5 * (1 - a/pi) * W: 0.5 * s is exact, so (0.5 * s) * W == s * (0.5 * W) exactly.
        col_scale=0.5 * w,
        fov_down=fov_down,
        fov=fov_up - fov_down,
        max_range=float(config.max_range),
        offset=float(config.bev_height_offset),
        riv_lo=config.range_bands[0],
        riv_hi=config.range_bands[-1],
        riv_inner=tuple(config.range_bands[1:-1]),
        bev_lo=config.height_bands[0],
        bev_hi=config.height_bands[-1],
        bev_inner=tuple(config.height_bands[1:-1]),
        include_all=config.include_all_layers,
        # Every range band inside (0, max_range): the all-points channel is the pixelwise min
        # of the band channels plus the few points no band takes (exactly on an inner edge).
        riv_all_from_bands=config.include_all_layers and config.range_bands[-1] <= config.max_range,
        riv_channels=config.riv_channels,
        channels=config.channels,
    )


# A BEV row from hypot(x, y) agrees with the released d * cos(asin(z / d)) to ~1e-13 rows for
# d < max_range (a few float64 roundings of the same quantity); rows within this margin of a
# row border are recomputed the released way. The margin is 10^4 times the error.
_ROW_MARGIN: Final = 1e-9


class _Workspace:
    """Scratch arrays for one chunk, reused for every chunk of a call (no allocation per pass)."""

    def __init__(self, size: int) -> None:
        self.f = np.empty((10, size), dtype=np.float64)
        self.b = np.empty((3, size), dtype=np.bool_)
        self.i = np.empty(size, dtype=np.intp)
        self.k = np.empty(size, dtype=np.uint8)
        self.v = np.empty(size, dtype=np.float32)


def _check_points(points: object, what: str) -> npt.NDArray[np.floating[Any]]:
    if not isinstance(points, np.ndarray):
        raise InvalidArgumentError(f"{what} must be a numpy array, got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidArgumentError(
            f"{what} must be [N, >=3] (x, y, z first), got shape {points.shape}"
        )
    if points.dtype not in _FLOAT_DTYPES:
        raise InvalidArgumentError(f"{what} must be float32 or float64, got {points.dtype}")
    return points


def _scatter_chunk(
    xyz: npt.NDArray[np.floating[Any]],
    plan: _Plan,
    ws: _Workspace,
    buf: npt.NDArray[np.float32],
    base: int,
    trash: int,
) -> None:
    """Project one chunk of one cloud into ``buf`` (the cloud's channels start at ``base``)."""
    m = xyz.shape[0]
    f = ws.f[:, :m]
    x, y, z, s, d, u, p, vr, vb, t = f
    b1, b2, b3 = ws.b[:, :m]
    idx = ws.i[:m]
    val = ws.v[:m]
    hw = float(plan.hw)
    w = float(plan.width)
    top = plan.height - 1.0
    np.copyto(f[:3], xyz[:, :3].T)

    # Range in np.linalg.norm's order, (x*x + y*y) + z*z, keeping x*x + y*y for the BEV row.
    np.multiply(x, x, out=s)
    np.multiply(y, y, out=t)
    s += t
    np.multiply(z, z, out=t)
    np.add(s, t, out=d)
    np.sqrt(d, out=d)

    # Column. 1 - a/pi lies in [0, 2], so only the upper clip can bind. Any non-finite
    # coordinate makes d NaN or inf; such points fail every band test and go to the spare slot.
    np.arctan2(y, x, out=u)
    u /= math.pi
    np.subtract(1.0, u, out=u)
    u *= plan.col_scale
    np.floor(u, out=u)
    np.minimum(u, w - 1.0, out=u)

    # RIV pixel = row * W + u, row from the elevation asin(z / d).
    np.divide(z, d, out=p)
    np.arcsin(p, out=p)
    np.subtract(p, plan.fov_down, out=vr)
    vr /= plan.fov
    np.subtract(1.0, vr, out=vr)
    vr *= plan.height
    np.floor(vr, out=vr)
    np.clip(vr, 0.0, top, out=vr)
    vr *= w
    vr += u

    # BEV pixel. The row value is >= 0, so only the upper clip can bind.
    np.sqrt(s, out=t)
    t *= plan.height / plan.max_range
    np.floor(t, out=vb)
    np.subtract(t, vb, out=t)
    np.less(t, _ROW_MARGIN, out=b1)
    np.greater(t, 1.0 - _ROW_MARGIN, out=b2)
    b1 |= b2
    if b1.any():
        near = np.flatnonzero(b1)
        exact = np.cos(p[near])
        exact *= d[near]
        exact /= plan.max_range
        exact *= plan.height
        vb[near] = np.floor(exact)
    np.minimum(vb, top, out=vb)
    vb *= w
    vb += u

    # RIV: value d, nearest wins; range band k is channel first + k.
    np.copyto(val, d, casting="same_kind")
    np.greater(d, plan.riv_lo, out=b1)
    np.less(d, plan.riv_hi, out=b2)
    b1 &= b2
    for edge in plan.riv_inner:
        np.not_equal(d, edge, out=b2)
        b1 &= b2
    _band_offsets(d, plan.riv_inner, b2, ws.k[:m], hw, t)
    t += vr
    t += float(base + (plan.hw if plan.include_all else 0))
    _to_index(t, b1, b2, trash, idx)
    np.minimum.at(buf, idx, val)
    if plan.include_all:
        # b2 holds "in no band". The all-points channel keeps 0 < d < max_range.
        np.greater(d, 0.0, out=b1)
        np.less(d, plan.max_range, out=b3)
        b1 &= b3
        if plan.riv_all_from_bands:
            b1 &= b2
            _scatter_some(buf, vr, base, b1, val, np.minimum)
        else:
            np.add(vr, float(base), out=t)
            _to_index(t, b1, b2, trash, idx)
            np.minimum.at(buf, idx, val)

    # BEV: value z + offset, highest wins; every BEV channel needs 0 < d < max_range.
    np.add(z, plan.offset, out=t)
    np.copyto(val, t, casting="same_kind")
    np.greater(d, 0.0, out=b1)
    np.less(d, plan.max_range, out=b2)
    b1 &= b2
    np.greater(z, plan.bev_lo, out=b2)
    b1 &= b2
    np.less(z, plan.bev_hi, out=b2)
    b1 &= b2
    bev0 = base + plan.riv_channels * plan.hw
    if plan.include_all:
        np.copyto(b3, b1)
    for edge in plan.bev_inner:
        np.not_equal(z, edge, out=b2)
        b1 &= b2
    _band_offsets(z, plan.bev_inner, b2, ws.k[:m], hw, t)
    t += vb
    t += float(bev0 + (plan.hw if plan.include_all else 0))
    _to_index(t, b1, b2, trash, idx)
    np.maximum.at(buf, idx, val)
    if plan.include_all:
        # Height bands always lie inside the all-heights range: only points exactly on an
        # inner edge reach the all-heights channel without a band.
        b2 &= b3
        _scatter_some(buf, vb, bev0, b2, val, np.maximum)


def _band_offsets(
    q: npt.NDArray[np.float64],
    inner: tuple[float, ...],
    scratch: npt.NDArray[np.bool_],
    count: npt.NDArray[np.uint8],
    hw: float,
    out: npt.NDArray[np.float64],
) -> None:
    """``out`` = band number * H * W, the band number counting the inner edges below ``q``."""
    if not inner:
        out.fill(0.0)
        return
    count.fill(0)
    for edge in inner:
        np.greater(q, edge, out=scratch)
        count += scratch.view(np.uint8)
    np.multiply(count, hw, out=out)


def _to_index(
    t: npt.NDArray[np.float64],
    keep: npt.NDArray[np.bool_],
    scratch: npt.NDArray[np.bool_],
    trash: int,
    idx: npt.NDArray[np.intp],
) -> None:
    """Float pixel indices to ``idx``, points not kept going to the spare slot; scratch = ~keep."""
    np.logical_not(keep, out=scratch)
    np.copyto(t, float(trash), where=scratch)
    np.copyto(idx, t, casting="unsafe")


def _scatter_some(
    buf: npt.NDArray[np.float32],
    pixel: npt.NDArray[np.float64],
    offset: int,
    select: npt.NDArray[np.bool_],
    val: npt.NDArray[np.float32],
    op: np.ufunc,
) -> None:
    """Scatter the (usually zero) selected points into one channel starting at ``offset``."""
    if select.any():
        sel = np.flatnonzero(select)
        op.at(buf, pixel[sel].astype(np.intp) + offset, val[sel])


def _project_clouds(
    clouds: Sequence[npt.NDArray[np.floating[Any]]], config: ProjectionConfig
) -> npt.NDArray[np.float32]:
    plan = _plan(config)
    count = len(clouds)
    block = plan.channels * plan.hw
    trash = count * block
    buf = np.empty(trash + 1, dtype=np.float32)
    images = buf[:trash].reshape(count, plan.channels, plan.height, plan.width)
    cr = plan.riv_channels
    riv = images[:, :cr]
    bev = images[:, cr:]
    riv.fill(np.inf)
    bev.fill(-np.inf)
    largest = max((c.shape[0] for c in clouds), default=0)
    if largest:
        ws = _Workspace(min(largest, CHUNK_POINTS))
        with np.errstate(invalid="ignore", divide="ignore"):
            for b, cloud in enumerate(clouds):
                for start in range(0, cloud.shape[0], CHUNK_POINTS):
                    chunk = cloud[start : start + CHUNK_POINTS]
                    _scatter_chunk(chunk, plan, ws, buf, b * block, trash)
    if plan.riv_all_from_bands:
        for c in range(1, cr):
            np.minimum(riv[:, 0], riv[:, c], out=riv[:, 0])
    if plan.include_all:
        for c in range(1, plan.channels - cr):
            np.maximum(bev[:, 0], bev[:, c], out=bev[:, 0])
    np.copyto(riv, np.float32(RIV_EMPTY), where=riv == np.inf)
    np.copyto(bev, np.float32(BEV_EMPTY), where=bev == -np.inf)
    return images


def project(points: np.ndarray, config: ProjectionConfig | str) -> npt.NDArray[np.float32]:
    """One cloud ``[N, >=3]`` (float32 or float64; columns past z ignored) to ``[C, H, W]``.

    Bit-identical to the released projection for the official preset. Points with d == 0 or a
    non-finite coordinate land nowhere. ``config`` is a config or a preset name.
    """
    cfg = _resolve(config)
    cloud = _check_points(points, "points")
    image: npt.NDArray[np.float32] = _project_clouds([cloud], cfg)[0]
    return image


def project_batch(
    clouds: Sequence[np.ndarray], config: ProjectionConfig | str
) -> npt.NDArray[np.float32]:
    """Several clouds to ``[B, C, H, W]``, identical to stacking :func:`project` of each."""
    cfg = _resolve(config)
    if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
        raise InvalidArgumentError("clouds must be a sequence of [N, >=3] arrays; use project()")
    checked = [_check_points(c, f"clouds[{i}]") for i, c in enumerate(clouds)]
    return _project_clouds(checked, cfg)


def scan_context(
    points: np.ndarray,
    *,
    rings: int = 20,
    sectors: int = 60,
    max_range: float = 80.0,
    z_offset: float = 2.0,
) -> npt.NDArray[np.float32]:
    """Scan Context (Kim & Kim, IROS 2018), the CVTNet paper's handcrafted baseline: ``[1, R, S]``.

    Polar bins around the sensor: ring ``floor(r / max_range * rings)`` with r = hypot(x, y)
    (points with r >= max_range dropped), sector ``floor(theta / 360 * sectors)`` with theta =
    atan2(y, x) in [0, 360) degrees, counter-clockwise from +x (so a yaw turn by a multiple of
    ``360 / sectors`` degrees rolls the sectors). A bin holds the highest point's ``z +
    z_offset``; empty bins are 0. The original adds the sensor height (2 m) so that the ground
    is about 0 and bins with points are positive; a bin whose highest point is more than
    ``z_offset`` below the sensor stays negative, as in the original C++. The Scan Context model
    keeps this image whole; retrieval compares it by the column-shift distance
    (:mod:`cvtstream.models.scancontext`).
    """
    cloud = _check_points(points, "points")
    for name, value in (("rings", rings), ("sectors", sectors)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InvalidArgumentError(f"{name} must be a positive whole number, got {value!r}")
    if not math.isfinite(max_range) or max_range <= 0:
        raise InvalidArgumentError(
            f"max_range must be a positive number of metres, got {max_range!r}"
        )
    if not math.isfinite(z_offset):
        raise InvalidArgumentError(f"z_offset must be finite, got {z_offset!r}")
    xyz = np.asarray(cloud[:, :3], dtype=np.float64)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    with np.errstate(invalid="ignore"):
        r = np.hypot(x, y)
        keep = (r < max_range) & np.isfinite(z) & np.isfinite(r)
    x, y, z, r = x[keep], y[keep], z[keep], r[keep]
    ring = np.minimum(np.floor(r / max_range * rings), rings - 1).astype(np.intp)
    theta = np.arctan2(y, x)
    theta = np.where(theta < 0, theta + 2.0 * math.pi, theta)
    sector = np.minimum(np.floor(theta / (2.0 * math.pi) * sectors), sectors - 1).astype(np.intp)
    grid = np.full(rings * sectors, -np.inf, dtype=np.float64)
    np.maximum.at(grid, ring * sectors + sector, z + z_offset)
    grid[np.isneginf(grid)] = 0.0
    return grid.astype(np.float32).reshape(1, rings, sectors)

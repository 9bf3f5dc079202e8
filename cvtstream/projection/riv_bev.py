"""CVTNet's input: LiDAR points to its multi-layer range view (RIV) and bird's-eye view (BEV).

Both views share the column ``u = floor(0.5 * (1 - atan2(y, x) / pi) * W)``, so a yaw turn by
``k * 360 / W`` degrees is a circular shift by ``k`` columns of every channel; that alignment is
what CVTNet's cross-view attention relies on. The ``official-nclt`` preset reproduces the
authors' released ``tools/gen_ri_bev.py`` bit for bit.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from cvtstream.errors import InvalidArgumentError
from cvtstream.projection.config import ProjectionConfig
from cvtstream.projection.points import check_points
from cvtstream.projection.presets import resolve

__all__ = ["BEV_EMPTY", "CHUNK_POINTS", "RIV_EMPTY", "project", "project_batch"]

CHUNK_POINTS: Final = 32768
"""Points per pass: the float64 temporaries (10 x 256 KiB) stay in cache; a 30k scan is one pass."""

RIV_EMPTY: Final = -1.0
"""Value of a RIV pixel no point fell into (the released value)."""
BEV_EMPTY: Final = 0.0
"""Value of a BEV pixel no point fell into (the released value)."""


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


def _scatter_chunk(
    xyz: npt.NDArray[np.floating[Any]],
    plan: _Plan,
    ws: _Workspace,
    buf: npt.NDArray[np.float32],
    base: int,
    trash: int,
) -> None:
    """Project one chunk of one cloud into ``buf`` (the cloud's channels start at ``base``).

    The ``official-nclt`` preset and :func:`project` reproduce the authors' released
    ``tools/gen_ri_bev.py`` bit for bit (the fixtures in ``shared/reference/projection`` are its
    output). That needs the released float64 arithmetic, operation by operation:

    - range ``sqrt((x*x + y*y) + z*z)``;
    - RIV row ``floor((1 - (asin(z/d) - fov_down) / fov) * H)``;
    - BEV row ``floor(d * cos(asin(z/d)) / max_range * H)``, not ``hypot(x, y)``: the floors can
      differ. The BEV row is taken from ``hypot`` first and redone the released way wherever it
      lies within 1e-9 rows of a border, 10^4 times the largest difference;
    - values cast to float32 only at the end.

    Band bounds are strict and a point exactly on an inner edge belongs to no band. Collisions
    keep the nearest point (RIV) and the highest point (BEV); the stored value is the one
    compared, so that is a plain min/max per pixel and no sort is needed.
    """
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
    """The images of ``clouds``, ``[B, C, H, W]``.

    The work is a few dozen elementwise passes and two scatters per view. Points go through in
    chunks of :data:`CHUNK_POINTS` so the float64 temporaries stay in the CPU cache, every pass
    writes into preallocated buffers, trigonometry is computed once per point (the released script
    recomputes it in 16 projection calls), and all layers of a view are filled by one
    ``np.minimum.at`` / ``np.maximum.at`` into a flat ``[B * C * H * W]`` buffer in which points
    outside every band go to one spare slot at the end. :func:`project_batch` shares that buffer
    across the batch.
    """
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
    cfg = resolve(config)
    cloud = check_points(points, "points")
    image: npt.NDArray[np.float32] = _project_clouds([cloud], cfg)[0]
    return image


def project_batch(
    clouds: Sequence[np.ndarray], config: ProjectionConfig | str
) -> npt.NDArray[np.float32]:
    """Several clouds to ``[B, C, H, W]``, identical to stacking :func:`project` of each."""
    cfg = resolve(config)
    if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
        raise InvalidArgumentError("clouds must be a sequence of [N, >=3] arrays; use project()")
    checked = [check_points(c, f"clouds[{i}]") for i, c in enumerate(clouds)]
    return _project_clouds(checked, cfg)

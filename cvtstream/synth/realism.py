"""Synthetic scans judged against thousands of real ones, as bird's-eye density images.

One real scan says little about a simulator, and points or range images of real sweeps are
scarce; but ``shared/data/real/bevplace-kitti`` holds one 151 x 151 bird's-eye density image
per real HDL-64E scan of KITTI 00, 02, 05 and 06 (13,064 in all). So synthetic sweeps are
rendered the way those images were (:func:`render_bev_density`, the recipe measured in
``shared/data/README.md``), and both are summarised alike (:func:`image_statistics`): how much
of the image is occupied, where (radial profile), how dense (value histogram), how fine the
structure is (occupancy power spectrum) and how much of it the next scan still sees
(persistence). The real sequences' own spread is the yardstick a simulated world should fall
within.

* :func:`render_bev_density`: [N, >=3] sensor-frame points -> a uint8 151 x 151 image.
* :func:`ground_heights`: each point's height above a ground plane fitted to the scan.
* :func:`image_statistics`: per-image and mean/std statistics of consecutive images.
* :func:`real_statistics`: those statistics for every sequence of the real image set.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Literal, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "BEV_CELL",
    "BEV_CENTRE",
    "BEV_SIZE",
    "DENSITY_BINS",
    "KITTI_SENSOR_HEIGHT",
    "MIN_HEIGHT",
    "RADIAL_BANDS",
    "SPECTRUM_BANDS",
    "ImageStatistics",
    "ground_heights",
    "image_statistics",
    "real_statistics",
    "render_bev_density",
    "sequence_images",
    "statistic_names",
]

BEV_SIZE = 151  # pixels a side
BEV_CELL = 0.4  # metres a pixel
BEV_CENTRE = 75  # row = 75 - floor(x / 0.4), col = 75 - floor(y / 0.4)
CROP = 25.0  # |x|, |y|, |z| < 25 m in the sensor frame
VOXEL = 0.3  # metres, voxels anchored at 0
MAX_COUNT = 10  # points per pixel are counted up to this
MIN_HEIGHT = 0.53  # metres above the ground: lower points (the road) are not drawn
KITTI_SENSOR_HEIGHT = 1.73  # KITTI's HDL-64E above the road: the cut is z > -1.2 m

#: Radial bands (m from the centre pixel) of the occupancy profile.
RADIAL_BANDS: tuple[tuple[float, float], ...] = (
    (0.0, 2.0),
    (2.0, 4.0),
    (4.0, 8.0),
    (8.0, 14.0),
    (14.0, 20.0),
    (20.0, 30.0),
)
#: Pixel-value bins (inclusive) of the density histogram. With a scan's densest pixel at the
#: cap of 10 points the values are 26 (1 point), 51, 76, 102, ..., 230, 255 (10 or more).
DENSITY_BINS: tuple[tuple[int, int], ...] = ((1, 26), (27, 76), (77, 153), (154, 254), (255, 255))
#: Wavelength bands (m) of the occupancy power spectrum, longest first.
SPECTRUM_BANDS: tuple[tuple[float, float], ...] = (
    (math.inf, 8.0),
    (8.0, 4.0),
    (4.0, 2.0),
    (2.0, 0.0),
)

_CHUNK = 256  # images per FFT batch: bounds memory on sequences of thousands


class ImageStatistics(TypedDict):
    """What :func:`image_statistics` returns. ``per_image[name]`` has one value per image,
    except ``persistence``: one per consecutive pair (``images - 1``). ``mean`` and ``std``
    are over those values (population std; NaN where there are none)."""

    images: int
    per_image: dict[str, list[float]]
    mean: dict[str, float]
    std: dict[str, float]


def _band_label(lo: float, hi: float, unit: str = "m") -> str:
    if math.isinf(lo):
        return f">{hi:g} {unit}"
    if hi == 0.0:
        return f"<{lo:g} {unit}"
    return f"{min(lo, hi):g}-{max(lo, hi):g} {unit}"


def statistic_names() -> list[str]:
    """The statistics' names, in table order (the keys of :class:`ImageStatistics`' dicts)."""
    names = ["occupied pixels"]
    names += [f"occupied {_band_label(lo, hi)}" for lo, hi in RADIAL_BANDS]
    names += [
        "value 255 (saturated)" if lo == hi else f"value {lo}-{hi}" for lo, hi in DENSITY_BINS
    ]
    names += [f"power, wavelength {_band_label(lo, hi)}" for lo, hi in SPECTRUM_BANDS]
    names.append("persistence")
    return names


def ground_heights(xyz: ArrayLike) -> NDArray[np.float64]:
    """Height of every point above the ground plane, fitted to the scan itself (RANSAC on the
    points below the sensor, then least squares on the inliers): the same rule for real and
    synthetic scans, whatever the mount height and tilt."""
    pts = np.asarray(xyz, dtype=np.float64)[:, :3]
    rng = np.random.default_rng(0)
    h = np.hypot(pts[:, 0], pts[:, 1])
    low = pts[(pts[:, 2] < -0.4) & (h > 3.0) & (h < 30.0)]
    if len(low) < 50:
        return pts[:, 2] - float(np.min(pts[:, 2])) if len(pts) else pts[:, 2].copy()
    pool = low[rng.choice(len(low), min(len(low), 5000), replace=False)]
    best: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
    best_count = -1
    for _ in range(300):
        a, b, c = pool[rng.choice(len(pool), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = float(np.linalg.norm(normal))
        if norm < 1e-9 or abs(normal[2]) / norm < math.cos(math.radians(10.0)):
            continue
        normal = normal / norm
        count = int((np.abs((pool - a) @ normal) < 0.12).sum())
        if count > best_count:
            best, best_count = (a, normal), count
    if best is None:
        return pts[:, 2] - float(np.percentile(low[:, 2], 50))
    a, normal = best
    inl = pool[np.abs((pool - a) @ normal) < 0.12]
    design = np.c_[inl[:, 0], inl[:, 1], np.ones(len(inl))]
    coef, *_ = np.linalg.lstsq(design, inl[:, 2], rcond=None)
    heights: NDArray[np.float64] = pts[:, 2] - (coef[0] * pts[:, 0] + coef[1] * pts[:, 1] + coef[2])
    return heights


def render_bev_density(
    points: ArrayLike,
    ground_height: float | Literal["fit"] = KITTI_SENSOR_HEIGHT,
    *,
    min_height: float = MIN_HEIGHT,
) -> NDArray[np.uint8]:
    """The bird's-eye density image of one scan, rendered as the bevplace-kitti PNGs were.

    ``points`` are [N, >=3] in the sensor frame (x forward, y left, z up). Points are cropped
    to |x|, |y|, |z| < 25 m; those less than ``min_height`` above the ground are dropped (the
    PNGs hold no road); the rest are downsampled to one centroid per 0.3 m voxel (anchored at
    0), counted per 0.4 m pixel (row = 75 - floor(x / 0.4), col = 75 - floor(y / 0.4)) up to 10,
    and the image count x 10 is scaled so that its maximum is 255.

    ``ground_height`` says where the ground is: a number is the sensor's height above a flat,
    level ground (KITTI: 1.73 m, so the cut is z > -1.2 m); ``"fit"`` fits a plane to the scan
    (:func:`ground_heights`), for mounts whose height or tilt differ from session to session.
    Non-finite points and (0, 0, 0), which organized drivers write for no return, are ignored.
    """
    xyz = np.asarray(points, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"points must be [N, >=3], got shape {xyz.shape}")
    xyz = xyz[:, :3]
    xyz = xyz[np.isfinite(xyz).all(axis=1) & (np.abs(xyz).sum(axis=1) > 0.0)]
    if isinstance(ground_height, str):
        if ground_height != "fit":
            raise ValueError(f"ground_height must be a number or 'fit', got {ground_height!r}")
        height = ground_heights(xyz)
    else:
        height = xyz[:, 2] + float(ground_height)
    keep = (np.abs(xyz) < CROP).all(axis=1) & (height >= min_height)
    xyz = xyz[keep]
    image = np.zeros((BEV_SIZE, BEV_SIZE), dtype=np.uint8)
    if len(xyz) == 0:
        return image
    # One centroid per voxel: |coordinate| < 25 m gives voxel indices within +-84.
    vox = np.floor(xyz / VOXEL).astype(np.int64) + 128
    key = vox[:, 0] + 256 * (vox[:, 1] + 256 * vox[:, 2])
    _, inverse, size = np.unique(key, return_inverse=True, return_counts=True)
    cx = np.bincount(inverse, weights=xyz[:, 0]) / size
    cy = np.bincount(inverse, weights=xyz[:, 1]) / size
    row = BEV_CENTRE - np.floor(cx / BEV_CELL).astype(np.int64)
    col = BEV_CENTRE - np.floor(cy / BEV_CELL).astype(np.int64)
    inside = (row >= 0) & (row < BEV_SIZE) & (col >= 0) & (col < BEV_SIZE)
    counts = np.bincount(row[inside] * BEV_SIZE + col[inside], minlength=BEV_SIZE * BEV_SIZE)
    value = np.minimum(np.minimum(counts, MAX_COUNT) * 10.0, 255.0)
    top = float(value.max())
    if top > 0.0:
        image = np.round(value / top * 255.0).astype(np.uint8).reshape(BEV_SIZE, BEV_SIZE)
    return image


def _radius_m() -> NDArray[np.float64]:
    """Each pixel's distance from the centre pixel, in metres."""
    idx = np.arange(BEV_SIZE) - BEV_CENTRE
    return BEV_CELL * np.hypot(idx[:, None], idx[None, :])


def _wavelength_m() -> NDArray[np.float64]:
    """Each FFT bin's spatial wavelength in metres (inf at DC)."""
    f = np.fft.fftfreq(BEV_SIZE, d=BEV_CELL)
    radial = np.hypot(f[:, None], f[None, :])
    with np.errstate(divide="ignore"):
        wavelength: NDArray[np.float64] = 1.0 / radial
    return wavelength


def _chunk_statistics(stack: NDArray[np.uint8]) -> dict[str, NDArray[np.float64]]:
    """The per-image statistics (all but persistence) of a [K, 151, 151] stack."""
    occ = stack > 0
    n_occ = occ.sum(axis=(1, 2)).astype(np.float64)
    out: dict[str, NDArray[np.float64]] = {"occupied pixels": n_occ}
    radius = _radius_m()
    for lo, hi in RADIAL_BANDS:
        band = (radius >= lo) & (radius < hi)
        out[f"occupied {_band_label(lo, hi)}"] = occ[:, band].mean(axis=1)
    denom = np.maximum(n_occ, 1.0)
    for lo, hi in DENSITY_BINS:
        name = "value 255 (saturated)" if lo == hi else f"value {lo}-{hi}"
        out[name] = ((stack >= lo) & (stack <= hi)).sum(axis=(1, 2)) / denom
    # Texture: the power spectrum of the mean-free binary occupancy, shared out by wavelength.
    centred = occ - occ.mean(axis=(1, 2), keepdims=True)
    power = np.abs(np.fft.fft2(centred)) ** 2
    total = np.maximum(power.sum(axis=(1, 2)), 1e-12)
    wavelength = _wavelength_m()
    for lo, hi in SPECTRUM_BANDS:
        band = (wavelength <= lo) & (wavelength > hi) & np.isfinite(wavelength)
        out[f"power, wavelength {_band_label(lo, hi)}"] = power[:, band].sum(axis=1) / total
    return out


def image_statistics(images: Iterable[ArrayLike]) -> ImageStatistics:
    """Statistics of consecutive bird's-eye images of one session, per image and their mean
    and std. Images are 151 x 151, occupied where non-zero.

    * ``occupied pixels``: how many pixels hold any point;
    * ``occupied A-B m``: the share of the pixels A to B m from the centre pixel that are
      occupied (the radial profile: how near and how far the scan reaches);
    * ``value A-B``: the share of occupied pixels whose value lies in A..B (the density
      histogram; ``value 255 (saturated)`` is the densest level);
    * ``power, wavelength ...``: the share of the mean-free binary occupancy's spatial power in
      each band of wavelengths (texture: few long walls against many small blobs);
    * ``persistence``: the share of an image's occupied pixels that are also occupied in the
      next image (how stable the scene is from one sweep to the next, motion included).

    Images are taken in chunks, so a generator over thousands of files needs little memory.
    """
    per: dict[str, list[float]] = {name: [] for name in statistic_names()}
    prev: NDArray[np.bool_] | None = None
    for stack in _chunks(images):
        for name, chunk in _chunk_statistics(stack).items():
            per[name].extend(float(v) for v in chunk)
        occ = stack > 0
        pairs = occ if prev is None else np.concatenate([prev[None], occ])
        shared = (pairs[:-1] & pairs[1:]).sum(axis=(1, 2))
        first = pairs[:-1].sum(axis=(1, 2))
        per["persistence"].extend(
            float(s / f) if f else math.nan for s, f in zip(shared, first, strict=True)
        )
        prev = occ[-1]
    mean: dict[str, float] = {}
    std: dict[str, float] = {}
    for name, values in per.items():
        arr = np.asarray(values, dtype=np.float64)
        arr = arr[np.isfinite(arr)]
        mean[name] = float(arr.mean()) if len(arr) else math.nan
        std[name] = float(arr.std()) if len(arr) else math.nan
    return {"images": len(per["occupied pixels"]), "per_image": per, "mean": mean, "std": std}


def _chunks(images: Iterable[ArrayLike]) -> Iterator[NDArray[np.uint8]]:
    batch: list[NDArray[np.uint8]] = []
    for image in images:
        arr = np.asarray(image)
        if arr.shape != (BEV_SIZE, BEV_SIZE):
            raise ValueError(f"images must be {BEV_SIZE} x {BEV_SIZE}, got {arr.shape}")
        batch.append(np.clip(arr, 0, 255).astype(np.uint8, copy=False))
        if len(batch) == _CHUNK:
            yield np.stack(batch)
            batch = []
    if batch:
        yield np.stack(batch)


def _read_pngs(paths: Iterable[Path]) -> Iterator[NDArray[np.uint8]]:
    from PIL import Image

    for path in paths:
        with Image.open(path) as im:
            yield np.asarray(im.convert("L"), dtype=np.uint8)


def sequence_images(root: Path | str) -> dict[str, list[Path]]:
    """The PNGs of each sequence under ``root`` (``root/SEQ/imgs/NNNNNN.png``), in frame
    order, by sequence name."""
    base = Path(root)
    out: dict[str, list[Path]] = {}
    for seq in sorted(p for p in base.iterdir() if (p / "imgs").is_dir()):
        files = sorted((seq / "imgs").glob("*.png"), key=lambda p: (len(p.stem), p.stem))
        if files:
            out[seq.name] = files
    return out


def real_statistics(root: Path | str) -> dict[str, ImageStatistics]:
    """:func:`image_statistics` of every sequence of a bevplace-kitti style image set
    (``root/SEQ/imgs/NNNNNN.png``, frames in order), by sequence name."""
    return {
        name: image_statistics(_read_pngs(files)) for name, files in sequence_images(root).items()
    }

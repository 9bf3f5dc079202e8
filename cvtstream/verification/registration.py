"""Registering two scans with small_gicp's GICP, and judging whether the result is a match.

Why small_gicp: a maintained library made for this (downsampling, covariances, k-d trees and
GICP in one package, with wheels). Measured against kiss-icp's registration from the same
yaw-only starts (``benchmarks/bench_registration.py``): GICP alone converges less often than
kiss-icp's wide correspondence search, but with the bird's-eye offset search and a wide first
pass below it succeeds as often or more, with half kiss-icp's rotation error and less CPU time
per true pair; kiss-icp gives up on false pairs sooner.

Conventions: the *target* is the database scan and the *source* the query scan, so the result
``T`` is the query sensor's pose in the database sensor's frame (``T_db_query``): a query
point ``p`` lands at ``T @ p`` in the database scan. Both scans stay in their own sensor
frames; the initial guess comes from the estimated yaw (and, when asked, the poses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field

from cvtstream.choices import VerifyInit
from cvtstream.config import Settings
from cvtstream.geometry import rotation_z

__all__ = [
    "Cloud",
    "Registration",
    "VerifySettings",
    "accepted",
    "offset_guess",
    "prepare",
    "register",
    "start",
    "yaw_transform",
]

Matrix = npt.NDArray[np.float64]


class VerifySettings(Settings):
    """How candidates are registered and when one counts as verified.

    The thresholds were chosen on simulated fleets of other seeds than the tests use (see
    ``benchmarks/bench_verify.py``): a true revisit registers with most of its points within
    ``inlier_m`` of the other scan, a false one does not, whatever GICP's own cost says.
    """

    what: ClassVar[str] = "verify settings"

    top: int = Field(default=1, ge=1, le=100, description="ranks per search registered")
    voxel_m: float = Field(default=0.5, gt=0, description="downsampling voxel before GICP")
    max_range_m: float = Field(default=80.0, gt=0, description="points farther are dropped")
    min_range_m: float = Field(default=2.0, ge=0, description="the vehicle itself is dropped")
    inlier_m: float = Field(default=1.0, gt=0, description="GICP's correspondence distance")
    coarse_m: float = Field(
        default=4.0, gt=0, description="a first, wide GICP pass's correspondence distance"
    )
    coarse_voxel_m: float = Field(
        default=1.5, gt=0, description="the query's downsampling voxel in the wide pass"
    )
    coarse_iterations: int = Field(default=15, ge=1, le=500)
    search_m: float = Field(
        default=16.0, ge=0, description="how far the bird's-eye correlation looks for the offset"
    )
    max_iterations: int = Field(default=30, ge=1, le=500)
    init: VerifyInit = Field(
        default="yaw",
        description="initial guess: the estimated yaw (no translation), or the poses' relative "
        "pose where both scans have one (the yaw where they do not)",
    )
    stamp_in_sweep: Literal["start", "middle", "end"] = Field(
        default="start",
        description="where in its sweep a scan's stamp lies: registering two sweeps as they "
        "are finds their relative pose at mid-sweep, which is moved to the stamps by each "
        "session's own motion over half a sweep (from the index's poses; middle: not moved)",
    )
    flip: bool = Field(
        default=True,
        description="also weigh the start turned by 180 deg, and register whichever the "
        "bird's-eye images agree with more: a yaw from a polar grid can mistake a street "
        "driven one way for the other",
    )
    max_offset_m: float = Field(
        default=15.0, gt=0, description="a registration farther apart is not a revisit"
    )
    max_tilt_deg: float = Field(
        default=5.0,
        gt=0,
        le=180,
        description="the two sensors' up axes at most this far apart: a vehicle revisiting a "
        "place stands on the same road (GICP can trade pitch for fit in a street canyon)",
    )
    min_inlier_ratio: float = Field(default=0.7, ge=0, le=1)
    max_fitness_m: float = Field(default=0.6, gt=0)
    threads: int = Field(default=1, ge=1, le=256, description="small_gicp threads per worker")
    logs: str | None = Field(
        default=None,
        description="the folder that holds the logs now, where they moved since indexing "
        "(where scans are read from: not part of the results' settings)",
    )


@dataclass(frozen=True)
class Registration:
    """What registering one pair gave."""

    transform: Matrix  # T_db_query, 4x4
    converged: bool
    iterations: int
    fitness: float  # RMS distance of inliers after registration, m
    inlier_ratio: float  # share of downsampled query points that are inliers


class Cloud:
    """A scan ready to register: downsampled, with covariances and a k-d tree (small_gicp's),
    and its coarser copy for a wide first pass, made when it is first a source."""

    def __init__(self, points: Any, tree: Any, cropped: Matrix, settings: VerifySettings) -> None:
        self.points = points
        self.tree = tree
        self.xyz: Matrix = np.asarray(points.points())[:, :3]
        self._cropped = cropped
        self._settings = settings
        self._coarse: Any = None
        self._plan: npt.NDArray[np.complex128] | None = None

    def coarse(self) -> Any:
        if self._coarse is None:
            s = self._settings
            self._coarse, _ = _gicp().preprocess_points(
                self._cropped, downsampling_resolution=s.coarse_voxel_m, num_threads=s.threads
            )
        return self._coarse

    @property
    def size(self) -> int:
        return int(self.points.size())

    def plan(self) -> npt.NDArray[np.complex128]:
        """The spectrum of this scan's bird's-eye structure image (kept: a database scan is
        the target of many queries)."""
        if self._plan is None:
            self._plan = np.fft.rfft2(_structure(self.xyz))
        return self._plan


_CELL_M = 0.5  # bird's-eye cells
_HALF_M = 40.0  # how far from the sensor the image reaches
_SIDE = int(2 * _HALF_M / _CELL_M)
_PAD = 2 * _SIDE  # zero-padded so shifts up to half the image do not wrap


def _structure(xyz: Matrix) -> npt.NDArray[np.float64]:
    """A zero-mean image of where the scan sees something standing (walls, poles, cars):
    points over half a metre above the scan's ground, on a grid around the sensor."""
    ground = float(np.percentile(xyz[:, 2], 5)) if len(xyz) else 0.0
    tall = xyz[(xyz[:, 2] > ground + 0.5) & (np.abs(xyz[:, :2]) < _HALF_M).all(axis=1)]
    ij = ((tall[:, :2] + _HALF_M) / _CELL_M).astype(np.int64)
    image = np.zeros((_PAD, _PAD))
    np.add.at(image, (ij[:, 0], ij[:, 1]), 1.0)
    image = np.minimum(image, 1.0)
    image[:_SIDE, :_SIDE] -= image[:_SIDE, :_SIDE].mean()
    image[_SIDE:, :] = 0.0
    image[:, _SIDE:] = 0.0
    return image


def offset_guess(
    target: Cloud, source: Cloud, rotation: Matrix, search_m: float
) -> tuple[Matrix, float]:
    """``rotation`` with the translation that best lays the source's standing structure over
    the target's, by cross-correlating bird's-eye images (one FFT pair), and how well they
    agree there: registration then starts within a metre or so wherever the revisit passed,
    not only where it drove over the same spot."""
    guess = np.array(rotation, dtype=np.float64)
    if search_m <= 0 or source.size == 0 or target.size == 0:
        return guess, 0.0
    turned = source.xyz @ guess[:3, :3].T
    corr = np.fft.irfft2(target.plan() * np.conj(np.fft.rfft2(_structure(turned))), s=(_PAD, _PAD))
    reach = int(search_m / _CELL_M)
    shifts = np.fft.fftfreq(_PAD, 1.0 / _PAD).astype(np.int64)
    near = np.abs(shifts) <= reach
    window = corr[np.ix_(near, near)]
    i, j = np.unravel_index(int(np.argmax(window)), window.shape)
    guess[0, 3] = shifts[near][i] * _CELL_M
    guess[1, 3] = shifts[near][j] * _CELL_M
    return guess, float(window[i, j])


def start(target: Cloud, source: Cloud, init: Matrix, settings: VerifySettings) -> Matrix:
    """Where GICP starts: ``init``'s rotation (or, with ``flip``, it turned by 180 degrees,
    whichever the bird's-eye images agree with more) and the offset found for it."""
    best = offset_guess(target, source, init, settings.search_m)
    if settings.flip and settings.search_m > 0:
        turned = offset_guess(target, source, init @ yaw_transform(180.0), settings.search_m)
        best = max(best, turned, key=lambda g: g[1])
    return best[0]


def _gicp() -> Any:
    import small_gicp

    return small_gicp


def prepare(xyz: npt.ArrayLike, settings: VerifySettings) -> Cloud:
    """Crop to the range band, downsample, estimate covariances, build the tree."""
    pts = np.asarray(xyz, dtype=np.float64)[:, :3]
    r = np.sqrt(np.einsum("ij,ij->i", pts[:, :2], pts[:, :2]))
    pts = np.ascontiguousarray(pts[(r >= settings.min_range_m) & (r <= settings.max_range_m)])
    cloud, tree = _gicp().preprocess_points(
        pts, downsampling_resolution=settings.voxel_m, num_threads=settings.threads
    )
    return Cloud(cloud, tree, pts, settings)


def yaw_transform(yaw_deg: float) -> Matrix:
    """A rotation about z by ``yaw_deg``."""
    return rotation_z(math.radians(yaw_deg))


def register(target: Cloud, source: Cloud, init: Matrix, settings: VerifySettings) -> Registration:
    """GICP from ``init`` (its rotation, or that turned by 180 degrees, kept; its translation
    searched for when ``search_m`` is set): a wide pass with the query's coarse copy, then a
    fine one. Fitness and inlier
    ratio are measured on the result, not taken from the solver's cost, so that they mean the
    same for every pair."""
    if target.size < 10 or source.size < 10:
        raise ValueError(f"too few points after downsampling ({source.size} and {target.size})")
    guess = start(target, source, np.asarray(init, dtype=np.float64), settings)
    passes = [(source.coarse(), settings.coarse_m, settings.coarse_iterations),
              (source.points, settings.inlier_m, settings.max_iterations)]  # fmt: skip
    if settings.coarse_m <= settings.inlier_m:
        passes = passes[1:]
    for points, distance, iterations in passes:
        result = _gicp().align(
            target.points, points, target.tree, guess, registration_type="GICP",
            max_correspondence_distance=distance, num_threads=settings.threads,
            max_iterations=iterations,
        )  # fmt: skip
        guess = np.asarray(result.T_target_source, dtype=np.float64)
    transform = guess
    moved = source.xyz @ transform[:3, :3].T + transform[:3, 3]
    _, sq = target.tree.batch_nearest_neighbor_search(moved, num_threads=settings.threads)
    sq = np.asarray(sq, dtype=np.float64)
    inliers = sq <= settings.inlier_m**2
    fitness = float(np.sqrt(sq[inliers].mean())) if inliers.any() else math.inf
    return Registration(
        transform=transform,
        converged=bool(result.converged),
        iterations=int(result.iterations),
        fitness=fitness,
        inlier_ratio=float(inliers.mean()),
    )


def accepted(reg: Registration, settings: VerifySettings) -> str | None:
    """None when ``reg`` verifies the candidate, else why not."""
    if not reg.converged:
        return f"did not converge in {reg.iterations} iterations"
    offset = float(np.linalg.norm(reg.transform[:3, 3]))
    if offset > settings.max_offset_m:
        return f"registered {offset:.1f} m apart > {settings.max_offset_m:g} m"
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(reg.transform[2, 2])))))
    if tilt > settings.max_tilt_deg:
        return f"up axes {tilt:.1f} deg apart > {settings.max_tilt_deg:g} deg"
    if reg.inlier_ratio < settings.min_inlier_ratio:
        return f"inlier ratio {reg.inlier_ratio:.2f} < {settings.min_inlier_ratio:g}"
    if reg.fitness > settings.max_fitness_m:
        return f"fitness {reg.fitness:.2f} m > {settings.max_fitness_m:g} m"
    return None

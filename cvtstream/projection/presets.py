"""The projection presets shipped in ``cvtstream/presets/projection.yaml``: by name, or the one
whose vertical FOV fits measured clouds (``preset: auto``).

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
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from cvtstream.config import load_presets as config_presets
from cvtstream.config import pick
from cvtstream.errors import ConfigError, InvalidArgumentError
from cvtstream.projection.config import ProjectionConfig

__all__ = [
    "GUESS_SCANS",
    "GUESS_TOLERANCE_DEG",
    "PresetGuess",
    "guess_log_preset",
    "guess_preset",
    "load_presets",
    "preset",
    "resolve",
]

_PRESET_FILE: Final = "projection.yaml"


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


def resolve(config: ProjectionConfig | str) -> ProjectionConfig:
    """``config`` itself, or the preset it names; anything else is an InvalidArgumentError."""
    if isinstance(config, ProjectionConfig):
        return config
    if isinstance(config, str):
        return preset(config)
    raise InvalidArgumentError(
        f"config must be a ProjectionConfig or a preset name, got {type(config).__name__}"
    )

"""What the projection tests share: the released fixtures, a plain transcription of the released
rules to check the projection against, and the sensor presets' datasheet values.

The fixtures are the released gen_ri_bev.py output on real scans; the oracle is a per-channel
transcription of the same rules (cvtnet-reference.md section 2), so configurations the fixtures
do not cover (other presets, edge cases, adversarial row borders) are checked too.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.projection import ProjectionConfig, preset
from tests.conftest import shared_path

FIXTURE_NAMES = (
    "kitti00_000052",
    "kitti00_000088",
    "kitti00_004501",
    "nclt_2012-01-15_1326652795280148",
)
SENSOR_PRESETS = {
    # name: (fov_up, fov_down, beams) given to for_sensor
    "hdl32e": (10.67, -30.67, 32),
    "vlp16": (15.0, -15.0, 16),
    "os1-64": (22.5, -22.5, 64),
    "os1-128": (22.5, -22.5, 128),
    "hesai-xt32": (15.0, -16.0, 32),
    "hesai-pandar64": (15.0, -25.0, 64),
}


def oracle(points: npt.NDArray[Any], cfg: ProjectionConfig) -> npt.NDArray[np.float32]:
    """The released rules, one channel at a time, nearest/highest by sorting (slow, obvious)."""
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    h, w = cfg.height, cfg.width
    fov_up = cfg.fov_up_deg / 180.0 * np.pi
    fov_down = cfg.fov_down_deg / 180.0 * np.pi
    fov = abs(fov_down) + abs(fov_up)
    riv = [(0.0, cfg.max_range)] if cfg.include_all_layers else []
    riv += list(itertools.pairwise(cfg.range_bands))
    bev = [(cfg.height_bands[0], cfg.height_bands[-1])] if cfg.include_all_layers else []
    bev += list(itertools.pairwise(cfg.height_bands))
    out = []
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.linalg.norm(xyz, 2, axis=1)
        for lo, hi in riv:
            v = xyz[(depth > lo) & (depth < hi)]
            d = depth[(depth > lo) & (depth < hi)]
            col = 0.5 * (-np.arctan2(v[:, 1], v[:, 0]) / np.pi + 1.0) * w
            row = (1.0 - (np.arcsin(v[:, 2] / d) + abs(fov_down)) / fov) * h
            col_i = np.maximum(0, np.minimum(w - 1, np.floor(col))).astype(np.intp)
            row_i = np.maximum(0, np.minimum(h - 1, np.floor(row))).astype(np.intp)
            order = np.argsort(d)[::-1]
            img = np.full((h, w), -1.0, dtype=np.float32)
            img[row_i[order], col_i[order]] = d[order]
            out.append(img)
        for lo, hi in bev:
            z_all = xyz[:, 2]
            keep = (depth > 0) & (depth < cfg.max_range) & (z_all > lo) & (z_all < hi)
            v, d = xyz[keep], depth[keep]
            col = 0.5 * (-np.arctan2(v[:, 1], v[:, 0]) / np.pi + 1.0) * w
            row = d * np.cos(np.arcsin(v[:, 2] / d)) / cfg.max_range * h
            col_i = np.maximum(0, np.minimum(w - 1, np.floor(col))).astype(np.intp)
            row_i = np.maximum(0, np.minimum(h - 1, np.floor(row))).astype(np.intp)
            order = np.argsort(v[:, 2])
            img = np.zeros((h, w), dtype=np.float32)
            img[row_i[order], col_i[order]] = v[order, 2] + cfg.bev_height_offset
            out.append(img)
    return np.stack(out)


def fixture(name: str) -> tuple[npt.NDArray[Any], npt.NDArray[np.float32]]:
    data = np.load(shared_path("reference", "projection", f"{name}.npz"))
    return data["points"], data["ri_bev"]


def official(**changes: Any) -> ProjectionConfig:
    return ProjectionConfig(**(preset("official-nclt").model_dump() | changes))

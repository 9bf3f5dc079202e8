"""Built-in demo data: a small street scanned by a 16-beam LiDAR, driven twice.

Real fleet logs cannot ship with the tool, so ``cvtstream demo`` writes two short sessions
(out and back along the same street) as real ROS 2 MCAP logs and runs the tool on them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cvtstream.sources.session_writer import SessionWriter

#: The demo sensor is a VLP-16 (16 beams, +-15 degrees): its projection preset.
DEMO_PRESET = "vlp16"
_BEAMS = np.deg2rad(np.linspace(-15.0, 15.0, 16))
_AZIMUTHS = np.deg2rad(np.arange(0.0, 360.0, 0.4))
_SENSOR_HEIGHT = 1.8
_MAX_RANGE = 100.0


def _street(rng: np.random.Generator) -> np.ndarray:
    """Axis-aligned boxes [K, 6] (xmin, ymin, zmin, xmax, ymax, zmax): buildings and poles."""
    boxes = []
    for side in (-1.0, 1.0):
        x = -20.0
        while x < 220.0:
            depth, length = rng.uniform(8, 15), rng.uniform(10, 25)
            y0 = side * rng.uniform(9, 12)
            y1 = y0 + side * depth
            boxes.append((x, min(y0, y1), 0.0, x + length, max(y0, y1), rng.uniform(5, 20)))
            x += length + rng.uniform(2, 8)
        for px in np.arange(-10.0, 220.0, 25.0) + rng.uniform(0, 5):
            py = side * 6.5
            boxes.append((px - 0.15, py - 0.15, 0.0, px + 0.15, py + 0.15, 7.0))
    return np.asarray(boxes, dtype=np.float64)


def _scan(
    boxes: np.ndarray, origin: np.ndarray, yaw: float, rng: np.random.Generator
) -> np.ndarray:
    """Ray-cast one sweep from ``origin`` (sensor frame points, x forward, z up)."""
    elev, azim = np.meshgrid(_BEAMS, _AZIMUTHS, indexing="ij")
    local = np.stack(
        [np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], axis=-1
    ).reshape(-1, 3)
    c, s = np.cos(yaw), np.sin(yaw)
    world = local @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    hit = np.full(len(world), np.inf)
    down = world[:, 2] < -1e-9
    hit[down] = -origin[2] / world[down, 2]  # the ground plane z = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / world
        t0 = (boxes[None, :, :3] - origin) * inv[:, None, :]
        t1 = (boxes[None, :, 3:] - origin) * inv[:, None, :]
    near = np.nanmax(np.minimum(t0, t1), axis=2)
    far = np.nanmin(np.maximum(t0, t1), axis=2)
    entry = np.where((far >= near) & (far > 0), np.maximum(near, 0.0), np.inf).min(axis=1)
    hit = np.minimum(hit, entry)
    keep = (hit < _MAX_RANGE) & (rng.random(len(hit)) > 0.02)
    ranges = hit[keep] + rng.normal(0.0, 0.02, keep.sum())
    points = local[keep] * ranges[:, None]
    intensity = rng.uniform(0, 100, (len(points), 1))
    return np.hstack([points, intensity]).astype(np.float32)


def write_demo_fleet(out: str | Path, *, scans: int = 40, seed: int = 7) -> list[Path]:
    """Write the two demo sessions into ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    boxes = _street(rng)
    t0 = 1_700_000_000_000_000_000
    paths = []
    for name, start, step, yaw in (
        ("drive_out", 0.0, 1.0, 0.0),
        ("drive_back", 200.0, -1.0, np.pi),
    ):
        path = out / f"{name}.mcap"
        with SessionWriter(path, lidar_topic="/velodyne_points", frame_id="velodyne") as writer:
            for i in range(scans):
                x = start + step * 5.0 * i
                pose = np.eye(4)
                pose[:3, :3] = [
                    [np.cos(yaw), -np.sin(yaw), 0],
                    [np.sin(yaw), np.cos(yaw), 0],
                    [0, 0, 1],
                ]
                pose[:3, 3] = [x, 0.0, _SENSOR_HEIGHT]
                points = _scan(boxes, pose[:3, 3], yaw, rng)
                writer.write_scan(t0 + i * 500_000_000, points, pose)  # 10 m/s
        paths.append(path)
        t0 += 3_600 * 1_000_000_000
    return paths

"""Pose graphs: the index's odometry and the verified loop closures, as g2o files and solved.

Why: place recognition finds where a fleet revisited itself; registration says exactly how the
two scans sit; a pose graph turns those into what a map needs, drift-free trajectories of
every session in one frame. Above verification in the data flow (it reads the index and the
matches table and nothing depends on it); GTSAM, for :func:`optimize` only, is the optional
extra ``cvtstream[optimize]`` and is imported when first needed.
"""

from cvtstream.posegraph.g2o import write_g2o
from cvtstream.posegraph.gnss import GnssPriors, GnssSettings, gnss_priors
from cvtstream.posegraph.graph import (
    Edges,
    NoiseModel,
    PoseGraph,
    SessionTrajectory,
    build_graph,
    read_trajectories,
)
from cvtstream.posegraph.optimize import OptimizedGraph, OptimizeSettings, optimize, write_tum
from cvtstream.posegraph.trajectory_error import (
    TrajectoryError,
    ate_rmse,
    rigid_alignment,
    trajectory_error,
)

__all__ = [
    "Edges",
    "GnssPriors",
    "GnssSettings",
    "NoiseModel",
    "OptimizeSettings",
    "OptimizedGraph",
    "PoseGraph",
    "SessionTrajectory",
    "TrajectoryError",
    "ate_rmse",
    "build_graph",
    "gnss_priors",
    "optimize",
    "read_trajectories",
    "rigid_alignment",
    "trajectory_error",
    "write_g2o",
    "write_tum",
]

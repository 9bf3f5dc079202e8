"""The closed sets of choices settings accept, each declared once.

Settings fields, library keywords and the command line's options all name these aliases, so a
choice has one spelling and one list of values. Import-light on purpose: the command line reads
them to build its options before any heavy module loads.
"""

from __future__ import annotations

from typing import Literal, get_args

__all__ = [
    "DEFAULT_TOP_K",
    "Against",
    "Axes",
    "Backend",
    "BevHead",
    "ComputePrecision",
    "DatasetKind",
    "DescriptorName",
    "Distance",
    "EngineKind",
    "EvalProtocol",
    "ExportFormat",
    "Labels",
    "Mining",
    "Precision",
    "Runtime",
    "SearchMethod",
    "ShiftSearch",
    "TrajectoryFormat",
    "VerifyInit",
    "World",
    "values",
]

#: Model precision a network computes in.
ComputePrecision = Literal["fp32", "bf16"]
#: Model precision asked for; ``auto`` takes bf16 where the CPU computes it natively.
Precision = Literal["auto", ComputePrecision]
#: Model runtime a network runs on.
Runtime = Literal["torch", "openvino"]
#: Model runtime asked for; ``auto`` takes OpenVINO where bf16 is native, else torch.
Backend = Literal["auto", Runtime]
#: CVTNet's bird's-eye-view NetVLAD head: as released, or as the paper describes it.
BevHead = Literal["released", "corrected"]
#: Training positives: within a distance, or by overlap of the range images.
Labels = Literal["distance", "overlap"]
#: Training negatives: random ones, or half of them the hardest.
Mining = Literal["random", "hard"]
#: Where jobs run: worker processes here, or actors of a Ray cluster.
EngineKind = Literal["local", "ray"]
#: FAISS search: ``auto`` picks exact or IVF-PQ by the database's size.
SearchMethod = Literal["auto", "exact", "ivfpq"]
#: Scan Context's column shifts: all of them, or the release's sector-key alignment first.
ShiftSearch = Literal["all", "sector-key"]
#: A query session against each database session on its own, or all others together.
Against = Literal["each", "all-others"]
#: Where registration starts: the estimated yaw, or the poses in the index.
VerifyInit = Literal["yaw", "prior"]
#: Whose evaluation radius a report uses by default.
EvalProtocol = Literal["nclt", "oxford", "kitti"]
#: How an imported method's descriptors compare.
Distance = Literal["l2", "cosine"]
#: What ``convert`` reads: dataset folders, or a rosbag2 / ROS 1 bag (rosbag).
DatasetKind = Literal["kitti", "nclt", "pcd", "rosbag"]
#: NCLT's axes: x forward, y left, z up; or the release's own.
Axes = Literal["flu", "released"]
#: How CVTNet is exported for deployment.
ExportFormat = Literal["torchscript", "onnx"]
#: the descriptors of :data:`cvtstream.descriptors.DESCRIPTORS`, named without loading them
DescriptorName = Literal["cvtnet", "scancontext"]
#: The simulated town: clean, or with traffic, people and irregular streets.
World = Literal["classic", "realistic"]

#: What ``cvtstream poses`` writes: TUM (stamped) or KITTI (3x4 a line), as evo reads them.
TrajectoryFormat = Literal["tum", "kitti"]


def values(choice: object) -> tuple[str, ...]:
    """The values of one of these aliases, in declaration order."""
    return tuple(str(v) for v in get_args(choice))


#: Results per query, the one default of ``match --top-k``, ``retrieval.search`` and
#: ``Index.search``.
DEFAULT_TOP_K = 20

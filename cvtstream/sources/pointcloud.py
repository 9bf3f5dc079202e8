"""Point-cloud layout decoding: PointCloud2 / foxglove.PointCloud bytes to float32 [N, C] arrays.

Messages describe their own binary layout (fields, offsets, strides, endianness), and real
drivers disagree on all of it, so everything here is validated against the actual buffer before
any numpy view is built: a lying header raises ``PointCloudLayoutError``, never an IndexError or
an allocation sized by the header. Decoding uses strided views onto the message buffer and one
output allocation (plus one more only when non-finite points must be dropped).

Conventions:

* Output columns are ``x, y, z`` and, when the cloud has a field named ``intensity`` (or ``i``
  when there is no ``intensity``), ``intensity``; every source type is cast to float32.
* Points whose x, y or z is NaN or +-inf *after* the cast to float32 are dropped and counted
  (so a float64 coordinate beyond the float32 range counts as non-finite).
* In an organized cloud (``height > 1``) a point at exactly (0, 0, 0) is "no return", the way
  organized drivers (ouster-ros, velodyne with ``organize_cloud``) fill beams that saw nothing;
  those are dropped and counted apart. An unorganized cloud keeps them.
* A NaN intensity is kept as NaN: it is not a geometric defect, and the consumer decides how to
  fill it.
* Every declared field is validated (known datatype, ``count >= 1``, inside ``point_step``),
  also fields that are not decoded, because a header that lies about one field is not trusted
  for the others.
"""

from __future__ import annotations

import base64
import binascii
import math
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cvtstream.errors import PointCloudLayoutError
from cvtstream.geometry import pose_from_quat

__all__ = [
    "POINTFIELD_DTYPES",
    "CloudLayout",
    "DecodedPoints",
    "PointField",
    "decode_foxglove_pointcloud",
    "decode_pointcloud2",
    "decode_points",
    "layout_from_pointcloud2",
]

POINTFIELD_DTYPES: dict[int, str] = {
    1: "i1",  # INT8
    2: "u1",  # UINT8
    3: "i2",  # INT16
    4: "u2",  # UINT16
    5: "i4",  # INT32
    6: "u4",  # UINT32
    7: "f4",  # FLOAT32
    8: "f8",  # FLOAT64
}
"""ROS ``sensor_msgs/PointField`` datatype code -> numpy base type (byte order added later)."""

# foxglove.PackedElementField.NumericType numbers its types in a different order than ROS.
_FOXGLOVE_TO_ROS: dict[int, int] = {1: 2, 2: 1, 3: 4, 4: 3, 5: 6, 6: 5, 7: 7, 8: 8}
_FOXGLOVE_TYPE_NAMES: dict[str, int] = {
    "UNKNOWN": 0,
    "UINT8": 1,
    "INT8": 2,
    "UINT16": 3,
    "INT16": 4,
    "UINT32": 5,
    "INT32": 6,
    "FLOAT32": 7,
    "FLOAT64": 8,
}

_XYZ = ("x", "y", "z")
_COLUMNS_XYZ = ("x", "y", "z")
_COLUMNS_XYZI = ("x", "y", "z", "intensity")

FloatArray = npt.NDArray[np.float32]


@dataclass(frozen=True)
class PointField:
    """One named field inside a point record, as in ``sensor_msgs/PointField``."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass(frozen=True)
class CloudLayout:
    """Everything needed to interpret a point-cloud byte buffer, detached from any message type."""

    fields: tuple[PointField, ...]
    point_step: int
    row_step: int
    width: int
    height: int
    is_bigendian: bool = False


# eq=False: comparing arrays element-wise inside a generated __eq__ would raise, not compare.
@dataclass(frozen=True, eq=False)
class DecodedPoints:
    """Decoded points plus the bookkeeping the caller needs to report what was dropped."""

    points: FloatArray
    """float32 [N, C], C-contiguous, columns as named in ``columns``."""
    columns: tuple[str, ...]
    """``("x", "y", "z")`` or ``("x", "y", "z", "intensity")``."""
    dropped_nonfinite: int
    """Points removed because x, y or z was NaN or +-inf."""
    total_points: int
    """``width * height`` before dropping."""
    dropped_no_return: int = 0
    """Points of an organized cloud removed because they sat at exactly (0, 0, 0)."""


@dataclass(frozen=True)
class _Plan:
    """A layout checked against its buffer: where each output column is read from."""

    n: int
    width: int
    height: int
    point_step: int
    row_step: int
    contiguous_rows: bool
    columns: tuple[str, ...]
    sources: tuple[tuple[int, np.dtype[Any]], ...]


def _short(value: object) -> str:
    """A bounded repr, so garbage input cannot produce a megabyte error message."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _as_int(value: object, what: str) -> int:
    """Accept Python or numpy integers only; anything else is a layout error."""
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise PointCloudLayoutError(f"{what} is not an integer: {_short(value)}") from None


def _as_buffer(data: object) -> memoryview:
    """A flat byte view of ``data`` without copying (lists of ints are converted once)."""
    if isinstance(data, (list, tuple)):
        try:
            data = bytes(data)
        except (TypeError, ValueError):
            raise PointCloudLayoutError("data is a sequence but not of byte values") from None
    try:
        view = memoryview(data)  # type: ignore[arg-type]
    except TypeError:
        raise PointCloudLayoutError(
            f"data is not a bytes-like buffer ({type(data).__name__})"
        ) from None
    if view.ndim == 1 and view.format in ("B", "b", "c"):
        return view if view.format == "B" else view.cast("B")
    if not view.c_contiguous:
        raise PointCloudLayoutError("data buffer is not contiguous")
    return view.cast("B")


def _plan(layout: CloudLayout, nbytes: int) -> _Plan:
    """Check a layout against a buffer of ``nbytes``; the only place that decides validity."""
    width = _as_int(layout.width, "width")
    height = _as_int(layout.height, "height")
    point_step = _as_int(layout.point_step, "point_step")
    row_step = _as_int(layout.row_step, "row_step")
    for what, value in (
        ("width", width),
        ("height", height),
        ("point_step", point_step),
        ("row_step", row_step),
    ):
        if value < 0:
            raise PointCloudLayoutError(f"{what} {value} is negative")
    n = width * height
    if n > 0 and point_step == 0:
        raise PointCloudLayoutError(f"point_step 0 must be positive for {n} points")

    order = ">" if layout.is_bigendian else "<"
    try:
        fields = tuple(layout.fields)
    except TypeError:
        raise PointCloudLayoutError(f"fields is not a sequence: {_short(layout.fields)}") from None
    by_name: dict[str, list[tuple[int, np.dtype[Any]]]] = {}
    for field in fields:
        name = getattr(field, "name", None)
        if not isinstance(name, str):
            raise PointCloudLayoutError(f"field name is not a string: {_short(name)}")
        offset = _as_int(getattr(field, "offset", None), f"field {name!r} offset")
        datatype = _as_int(getattr(field, "datatype", None), f"field {name!r} datatype")
        count = _as_int(getattr(field, "count", None), f"field {name!r} count")
        base = POINTFIELD_DTYPES.get(datatype)
        if base is None:
            raise PointCloudLayoutError(f"field {name!r} has unknown datatype {datatype}")
        if count < 1:
            raise PointCloudLayoutError(f"field {name!r} has count {count} (must be >= 1)")
        if offset < 0:
            raise PointCloudLayoutError(f"field {name!r} has negative offset {offset}")
        dtype = np.dtype(order + base)
        size = dtype.itemsize * count
        if offset + size > point_step and not (n == 0 and point_step == 0):
            raise PointCloudLayoutError(
                f"field {name!r} (offset {offset}, {size} bytes) extends past point_step "
                f"{point_step}"
            )
        by_name.setdefault(name, []).append((offset, dtype))

    missing = [axis for axis in _XYZ if axis not in by_name]
    if missing:
        present = ", ".join(by_name) or "none"
        raise PointCloudLayoutError(
            f"missing field{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))} "
            f"(fields: {present})"
        )
    wanted = list(_XYZ)
    if "intensity" in by_name:
        wanted.append("intensity")
    elif "i" in by_name:
        wanted.append("i")
    for name in wanted:
        if len(by_name[name]) > 1:
            raise PointCloudLayoutError(f"field {name!r} appears {len(by_name[name])} times")
    sources = tuple(by_name[name][0] for name in wanted)
    columns = _COLUMNS_XYZI if len(wanted) == 4 else _COLUMNS_XYZ

    tight_row = width * point_step
    if height > 0 and row_step < tight_row:
        raise PointCloudLayoutError(
            f"row_step {row_step} is smaller than width*point_step {tight_row} "
            f"(width {width}, point_step {point_step})"
        )
    expected = height * row_step
    tight = n * point_step
    tight_ok = height == 1 or row_step == tight_row
    if nbytes != expected and not (nbytes == tight and (tight_ok or n == 0)):
        also = f" or {tight} (width*height*point_step)" if tight_ok and tight != expected else ""
        raise PointCloudLayoutError(
            f"data is {nbytes} bytes, expected {expected} (height {height} x row_step "
            f"{row_step}){also}"
        )
    return _Plan(
        n=n,
        width=width,
        height=height,
        point_step=point_step,
        row_step=row_step,
        contiguous_rows=height <= 1 or row_step == tight_row or nbytes == tight,
        columns=columns,
        sources=sources,
    )


def _uniform_run(sources: tuple[tuple[int, np.dtype[Any]], ...]) -> bool:
    """True when all columns share one dtype at consecutive offsets: one strided copy does all."""
    first_offset, dtype = sources[0]
    return all(
        dt == dtype and off == first_offset + k * dtype.itemsize
        for k, (off, dt) in enumerate(sources)
    )


def _read(buf: memoryview, plan: _Plan) -> FloatArray:
    """Copy (and cast) the planned columns out of ``buf`` into one new float32 [N, C] array."""
    n, ncol = plan.n, len(plan.columns)
    out = np.empty((n, ncol), dtype=np.float32)
    if plan.contiguous_rows:
        shape: tuple[int, ...] = (n,)
        strides: tuple[int, ...] = (plan.point_step,)
        target: npt.NDArray[np.float32] = out
    else:
        shape = (plan.height, plan.width)
        strides = (plan.row_step, plan.point_step)
        target = out.reshape(plan.height, plan.width, ncol)  # a view: out is C-contiguous
    with np.errstate(over="ignore", invalid="ignore"):
        if _uniform_run(plan.sources):
            offset, dtype = plan.sources[0]
            block = np.ndarray(
                (*shape, ncol),
                dtype=dtype,
                buffer=buf,
                offset=offset,
                strides=(*strides, dtype.itemsize),
            )
            np.copyto(target, block, casting="unsafe")
        else:
            for col, (offset, dtype) in enumerate(plan.sources):
                view = np.ndarray(shape, dtype=dtype, buffer=buf, offset=offset, strides=strides)
                np.copyto(target[..., col], view, casting="unsafe")
    return out


def _drop_nonfinite(points: FloatArray) -> tuple[FloatArray, int]:
    """Remove rows whose x, y or z is not finite; returns the kept rows and how many went."""
    if np.isfinite(points).all():  # one contiguous pass settles the common, all-finite case
        return points, 0
    finite = np.isfinite(points[:, 0])
    finite &= np.isfinite(points[:, 1])
    finite &= np.isfinite(points[:, 2])
    kept = int(np.count_nonzero(finite))
    if kept == points.shape[0]:
        return points, 0
    # compress is ~6x faster than boolean indexing of 2-D rows (points[finite]).
    return np.compress(finite, points, axis=0), points.shape[0] - kept


def _drop_no_return(points: FloatArray) -> tuple[FloatArray, int]:
    """Remove rows at exactly (0, 0, 0): an organized driver's beams without a return."""
    hit = points[:, 0] != 0.0
    hit |= points[:, 1] != 0.0
    hit |= points[:, 2] != 0.0
    kept = int(np.count_nonzero(hit))
    if kept == points.shape[0]:
        return points, 0
    return np.compress(hit, points, axis=0), points.shape[0] - kept


def decode_points(data: bytes | bytearray | memoryview, layout: CloudLayout) -> DecodedPoints:
    """Decode x, y, z (and intensity) from a raw point buffer described by ``layout``.

    The layout is validated against ``len(data)`` first; views are then built onto ``data``
    itself, so the only allocations are the output (and its compaction when points drop).
    """
    buf = _as_buffer(data)
    plan = _plan(layout, buf.nbytes)
    if plan.n == 0:
        empty = np.empty((0, len(plan.columns)), dtype=np.float32)
        return DecodedPoints(empty, plan.columns, 0, 0)
    points = _read(buf, plan)
    if all(dtype.kind in "iu" for _, dtype in plan.sources[:3]):
        dropped = 0  # integer coordinates are always finite
    else:
        points, dropped = _drop_nonfinite(points)
    no_return = 0
    if plan.height > 1:
        points, no_return = _drop_no_return(points)
    return DecodedPoints(points, plan.columns, dropped, plan.n, no_return)


def _get(msg: Any, key: str) -> Any:
    """Read ``key`` from a message object or its dict form; absence is a layout error."""
    if isinstance(msg, Mapping):
        if key not in msg:
            raise PointCloudLayoutError(f"message has no {key!r}")
        return msg[key]
    try:
        return getattr(msg, key)
    except AttributeError:
        raise PointCloudLayoutError(f"message has no {key!r}") from None


def _get_optional(msg: Any, key: str, default: Any = None) -> Any:
    """Like ``_get`` but for keys the format allows to be absent."""
    if isinstance(msg, Mapping):
        return msg.get(key, default)
    return getattr(msg, key, default)


def _iter_fields(msg: Any) -> list[Any]:
    """The message's field list, whatever sequence type the decoder produced."""
    raw = _get(msg, "fields")
    if isinstance(raw, (str, bytes)) or raw is None:
        raise PointCloudLayoutError(f"fields is not a sequence: {_short(raw)}")
    try:
        return list(raw)
    except TypeError:
        raise PointCloudLayoutError(f"fields is not a sequence: {_short(raw)}") from None


def _field_name(field: Any) -> str:
    """A field's name, which must be text: it is how x, y, z are found."""
    name = _get(field, "name")
    if not isinstance(name, str):
        raise PointCloudLayoutError(f"field name is not a string: {_short(name)}")
    return name


def _point_fields(
    msg: Any, datatype: Callable[[Any, str], int], *, counted: bool
) -> tuple[PointField, ...]:
    """The message's fields; ``datatype(field, name)`` reads a field's ROS type code.

    ``counted`` reads each field's optional ``count`` (ROS); without it every count is 1
    (foxglove fields have none).
    """
    fields = []
    for raw in _iter_fields(msg):
        name = _field_name(raw)
        offset = _as_int(_get(raw, "offset"), f"field {name!r} offset")
        code = datatype(raw, name)
        count = _as_int(_get_optional(raw, "count", 1), f"field {name!r} count") if counted else 1
        fields.append(PointField(name=name, offset=offset, datatype=code, count=count))
    return tuple(fields)


def _ros_type(field: Any, name: str) -> int:
    """A ROS PointField's datatype code."""
    return _as_int(_get(field, "datatype"), f"field {name!r} datatype")


def layout_from_pointcloud2(msg: Any) -> CloudLayout:
    """Extract the layout of a ROS 1 or ROS 2 ``sensor_msgs/PointCloud2`` (duck-typed).

    Only reads attributes, so any decoder's message objects (or their dict form) work.
    """
    return CloudLayout(
        fields=_point_fields(msg, _ros_type, counted=True),
        point_step=_as_int(_get(msg, "point_step"), "point_step"),
        row_step=_as_int(_get(msg, "row_step"), "row_step"),
        width=_as_int(_get(msg, "width"), "width"),
        height=_as_int(_get(msg, "height"), "height"),
        is_bigendian=bool(_get(msg, "is_bigendian")),
    )


def decode_pointcloud2(msg: Any) -> DecodedPoints:
    """Decode a ROS 1 or ROS 2 ``sensor_msgs/PointCloud2`` message object."""
    return decode_points(_get(msg, "data"), layout_from_pointcloud2(msg))


def _foxglove_type(field: Any, name: str) -> int:
    """Map a foxglove field's NumericType (number or enum name) to the ROS datatype code."""
    value = _get(field, "type")
    if isinstance(value, str):
        number = _FOXGLOVE_TYPE_NAMES.get(value.upper())
        if number is None:
            raise PointCloudLayoutError(f"field {name!r} has unknown type {_short(value)}")
    else:
        number = _as_int(value, f"field {name!r} type")
    ros = _FOXGLOVE_TO_ROS.get(number)
    if ros is None:
        raise PointCloudLayoutError(f"field {name!r} has unknown type {number}")
    return ros


def _float(value: Any, what: str) -> float:
    """A finite float from a pose component; anything else is a layout error."""
    try:
        result = float(value)
    except (TypeError, ValueError):
        raise PointCloudLayoutError(f"{what} is not a number: {_short(value)}") from None
    if not math.isfinite(result):
        raise PointCloudLayoutError(f"{what} is not finite: {result}")
    return result


def _pose_transform(msg: Any) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None:
    """Rotation matrix and translation of the cloud's pose, or None when it is the identity.

    A missing pose, or an all-zero quaternion (what protobuf reports for an unset one), means
    identity; other quaternions are normalised.
    """
    pose = _get_optional(msg, "pose")
    if pose is None:
        return None
    position = _get_optional(pose, "position")
    orientation = _get_optional(pose, "orientation")
    t = np.zeros(3)
    if position is not None:
        for k, axis in enumerate(_XYZ):
            t[k] = _float(_get_optional(position, axis, 0.0), f"pose.position.{axis}")
    qx = qy = qz = 0.0
    qw = 1.0
    if orientation is not None:
        qx, qy, qz, qw = (
            _float(_get_optional(orientation, axis, default), f"pose.orientation.{axis}")
            for axis, default in (("x", 0.0), ("y", 0.0), ("z", 0.0), ("w", 1.0))
        )
    if not t.any() and qx == qy == qz == 0.0:
        return None
    pose = pose_from_quat(qx, qy, qz, qw, *(float(v) for v in t))
    return (np.eye(3) if pose is None else pose[:3, :3].copy()), t  # None: a zero quaternion


def _foxglove_data(msg: Any) -> Any:
    """The point bytes: raw bytes in protobuf, base64 text in the JSON form."""
    data = _get(msg, "data")
    if isinstance(data, str):
        try:
            return base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError):
            raise PointCloudLayoutError("data is not valid base64") from None
    return data


def decode_foxglove_pointcloud(msg: Any) -> DecodedPoints:
    """Decode a ``foxglove.PointCloud`` (protobuf object or JSON dict) into frame_id coordinates.

    The format stores points relative to ``pose``; it is applied here so every decoder returns
    points in the message's frame.
    """
    stride = _as_int(_get(msg, "point_stride"), "point_stride")
    fields = _point_fields(msg, _foxglove_type, counted=False)
    buf = _as_buffer(_foxglove_data(msg))
    nbytes = buf.nbytes
    if stride < 0:
        raise PointCloudLayoutError(f"point_stride {stride} is negative")
    if stride == 0:
        if nbytes:
            raise PointCloudLayoutError(f"point_stride 0 with {nbytes} bytes of data")
        width = 0
    else:
        if nbytes % stride:
            raise PointCloudLayoutError(
                f"data is {nbytes} bytes, not a multiple of point_stride {stride}"
            )
        width = nbytes // stride
    layout = CloudLayout(
        fields=fields, point_step=stride, row_step=width * stride, width=width, height=1
    )
    decoded = decode_points(buf, layout)
    transform = _pose_transform(msg)
    if transform is None or decoded.points.shape[0] == 0:
        return decoded
    rot, t = transform
    points = decoded.points
    with np.errstate(over="ignore", invalid="ignore"):
        points[:, :3] = points[:, :3].astype(np.float64) @ rot.T + t
    points, dropped = _drop_nonfinite(points)
    return DecodedPoints(
        points, decoded.columns, decoded.dropped_nonfinite + dropped, decoded.total_points
    )

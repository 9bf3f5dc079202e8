"""Tests for the point-cloud layout decoder.

References are computed independently of the decoder: synthetic clouds are packed with numpy
structured dtypes (or ``struct``) and compared with the values that were packed; real clouds are
compared with byte-level unpacks and, for nebula, with the driver's own PCD output.
"""

from __future__ import annotations

import base64
import json
import math
import struct
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from cvtstream.errors import MessageDecodeError, PointCloudLayoutError
from cvtstream.sources.pointcloud import (
    POINTFIELD_DTYPES,
    CloudLayout,
    DecodedPoints,
    PointField,
    decode_foxglove_pointcloud,
    decode_pointcloud2,
    decode_points,
    layout_from_pointcloud2,
)
from tests.conftest import ROS1_POINTCLOUD2, shared_path
from tests.faults import EXAMPLES

INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
STRUCT_CHARS = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}

# (name, datatype, offset, count)
Spec = tuple[str, int, int, int]


# --------------------------------------------------------------------------- helpers


def _values(code: int, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Values that the type can hold exactly, spread over its range."""
    base = POINTFIELD_DTYPES[code]
    if base[0] in "iu":
        info = np.iinfo(base)
        return rng.integers(int(info.min), int(info.max), size=shape, endpoint=True).astype(base)
    return (rng.standard_normal(shape) * 50.0).astype(base)


def _pack(
    specs: Sequence[Spec],
    point_step: int,
    values: dict[str, np.ndarray],
    *,
    width: int,
    height: int = 1,
    row_pad: int = 0,
    big: bool = False,
    seed: int = 0,
) -> tuple[bytes, CloudLayout]:
    """Pack ``values`` (row-major, [N] or [N, count]) into a buffer with garbage padding."""
    order = ">" if big else "<"
    formats: list[Any] = []
    for _, code, _, count in specs:
        fmt = order + POINTFIELD_DTYPES[code]
        formats.append((fmt, (count,)) if count > 1 else fmt)
    sdt = np.dtype(
        {
            "names": [s[0] for s in specs],
            "formats": formats,
            "offsets": [s[2] for s in specs],
            "itemsize": point_step,
        }
    )
    row_step = width * point_step + row_pad
    raw = bytearray(np.random.default_rng(seed).bytes(height * row_step))
    for r in range(height):
        row = np.frombuffer(raw, dtype=sdt, count=width, offset=r * row_step)
        for name, _, _, _ in specs:
            row[name] = values[name][r * width : (r + 1) * width]
    layout = CloudLayout(
        fields=tuple(PointField(n, o, c, k) for n, c, o, k in specs),
        point_step=point_step,
        row_step=row_step,
        width=width,
        height=height,
        is_bigendian=big,
    )
    return bytes(raw), layout


def _first(values: np.ndarray) -> np.ndarray:
    """The first element of a (possibly count > 1) field, as float32."""
    return (values[:, 0] if values.ndim == 2 else values).astype(np.float32)


def _expected(values: dict[str, np.ndarray], intensity: str | None) -> np.ndarray:
    """Reference [N, C] float32: columns cast, rows with non-finite xyz removed."""
    cols = [_first(values[a]) for a in ("x", "y", "z")]
    if intensity is not None:
        cols.append(_first(values[intensity]))
    ref = np.stack(cols, axis=1) if cols[0].size else np.empty((0, len(cols)), np.float32)
    keep = np.isfinite(ref[:, :3]).all(axis=1)
    return ref[keep]


def _assert_contract(result: DecodedPoints) -> None:
    """Shape, dtype and bookkeeping every decode must satisfy."""
    pts = result.points
    assert pts.dtype == np.float32
    assert pts.ndim == 2 and pts.shape[1] == len(result.columns)
    assert pts.flags.c_contiguous
    assert result.columns in (("x", "y", "z"), ("x", "y", "z", "intensity"))
    assert pts.shape[0] + result.dropped_nonfinite == result.total_points
    assert np.isfinite(pts[:, :3]).all()


def _xyz_specs(code: int, gap: int = 0) -> list[Spec]:
    size = SIZES[code]
    return [(a, code, k * (size + gap), 1) for k, a in enumerate("xyz")]


# --------------------------------------------------------------------------- layouts


def test_pointfield_dtype_table_matches_ros_codes() -> None:
    assert POINTFIELD_DTYPES == {
        1: "i1",
        2: "u1",
        3: "i2",
        4: "u2",
        5: "i4",
        6: "u4",
        7: "f4",
        8: "f8",
    }


@pytest.mark.parametrize("code", sorted(POINTFIELD_DTYPES))
@pytest.mark.parametrize("big", [False, True])
def test_xyz_of_every_datatype(code: int, big: bool) -> None:
    rng = np.random.default_rng(code)
    n = 37
    specs = _xyz_specs(code, gap=1)
    point_step = specs[-1][2] + SIZES[code] + 3  # trailing padding
    values = {a: _values(code, (n,), rng) for a in "xyz"}
    data, layout = _pack(specs, point_step, values, width=n, big=big)
    result = decode_points(data, layout)
    _assert_contract(result)
    assert result.columns == ("x", "y", "z")
    np.testing.assert_array_equal(result.points, _expected(values, None))
    assert result.total_points == n and result.dropped_nonfinite == 0


@pytest.mark.parametrize("code", [UINT8, UINT16, INT16, UINT32, FLOAT32, FLOAT64])
def test_intensity_of_several_types(code: int) -> None:
    rng = np.random.default_rng(100 + code)
    n = 50
    specs = [*_xyz_specs(FLOAT32), ("intensity", code, 13, 1)]
    values = {a: _values(FLOAT32, (n,), rng) for a in "xyz"}
    values["intensity"] = _values(code, (n,), rng)
    data, layout = _pack(specs, 13 + SIZES[code] + 2, values, width=n)
    result = decode_points(data, layout)
    _assert_contract(result)
    assert result.columns == ("x", "y", "z", "intensity")
    np.testing.assert_array_equal(result.points, _expected(values, "intensity"))


def test_intensity_falls_back_to_i_and_prefers_intensity() -> None:
    rng = np.random.default_rng(7)
    n = 10
    values = {a: _values(FLOAT32, (n,), rng) for a in ("x", "y", "z", "i", "intensity")}
    specs_i = [*_xyz_specs(FLOAT32), ("i", FLOAT32, 12, 1)]
    data, layout = _pack(specs_i, 16, values, width=n)
    only_i = decode_points(data, layout)
    assert only_i.columns == ("x", "y", "z", "intensity")
    np.testing.assert_array_equal(only_i.points[:, 3], values["i"])

    specs_both = [*_xyz_specs(FLOAT32), ("i", FLOAT32, 12, 1), ("intensity", FLOAT32, 16, 1)]
    data, layout = _pack(specs_both, 20, values, width=n)
    both = decode_points(data, layout)
    np.testing.assert_array_equal(both.points[:, 3], values["intensity"])


def test_other_fields_ignored_and_no_intensity_gives_three_columns() -> None:
    rng = np.random.default_rng(8)
    n = 20
    specs = [("ring", UINT16, 0, 1), ("z", FLOAT32, 2, 1), ("x", FLOAT32, 6, 1)]
    specs += [("reflectivity", UINT16, 10, 1), ("y", FLOAT32, 12, 1), ("t", FLOAT64, 16, 1)]
    values = {s[0]: _values(s[1], (n,), rng) for s in specs}
    data, layout = _pack(specs, 24, values, width=n)
    result = decode_points(data, layout)
    assert result.columns == ("x", "y", "z")
    np.testing.assert_array_equal(result.points, _expected(values, None))


def test_organised_cloud_with_row_padding() -> None:
    rng = np.random.default_rng(9)
    width, height = 5, 4
    n = width * height
    specs = [*_xyz_specs(FLOAT32), ("intensity", UINT8, 12, 1)]
    values = {a: _values(FLOAT32, (n,), rng) for a in "xyz"}
    values["intensity"] = _values(UINT8, (n,), rng)
    data, layout = _pack(specs, 16, values, width=width, height=height, row_pad=7)
    assert layout.row_step == 87 and len(data) == 4 * 87
    result = decode_points(data, layout)
    _assert_contract(result)
    np.testing.assert_array_equal(result.points, _expected(values, "intensity"))


def test_big_endian_mixed_types() -> None:
    rng = np.random.default_rng(10)
    n = 33
    specs = [("x", FLOAT64, 0, 1), ("y", INT32, 8, 1), ("z", FLOAT32, 12, 1)]
    specs.append(("intensity", UINT16, 16, 1))
    values = {s[0]: _values(s[1], (n,), rng) for s in specs}
    data, layout = _pack(specs, 20, values, width=n, big=True)
    result = decode_points(data, layout)
    np.testing.assert_array_equal(result.points, _expected(values, "intensity"))
    # The same bytes read as little-endian must differ: the flag is honoured.
    little = decode_points(data, CloudLayout(layout.fields, 20, 20 * n, n, 1, False))
    assert little.points.shape != result.points.shape or not np.array_equal(
        little.points, result.points
    )


def test_big_endian_float32_fast_layout() -> None:
    rng = np.random.default_rng(11)
    n = 64
    specs = [*_xyz_specs(FLOAT32), ("intensity", FLOAT32, 12, 1)]
    values = {a: _values(FLOAT32, (n,), rng) for a in ("x", "y", "z", "intensity")}
    data, layout = _pack(specs, 16, values, width=n, big=True)
    np.testing.assert_array_equal(
        decode_points(data, layout).points, _expected(values, "intensity")
    )


def test_unaligned_float64_at_odd_offsets() -> None:
    rng = np.random.default_rng(12)
    n = 41
    specs = [("x", FLOAT64, 1, 1), ("y", FLOAT64, 9, 1), ("z", FLOAT64, 18, 1)]
    specs.append(("intensity", FLOAT32, 27, 1))
    values = {s[0]: _values(s[1], (n,), rng) for s in specs}
    data, layout = _pack(specs, 33, values, width=n)
    result = decode_points(data, layout)
    np.testing.assert_array_equal(result.points, _expected(values, "intensity"))


def test_cloudini_like_layout_with_unaligned_timestamp() -> None:
    rng = np.random.default_rng(13)
    n = 25
    specs = [*_xyz_specs(FLOAT32), ("intensity", FLOAT32, 12, 1), ("ring", UINT16, 16, 1)]
    specs.append(("timestamp", FLOAT64, 18, 1))
    values = {s[0]: _values(s[1], (n,), rng) for s in specs}
    data, layout = _pack(specs, 26, values, width=n)
    np.testing.assert_array_equal(
        decode_points(data, layout).points, _expected(values, "intensity")
    )


def test_count_greater_than_one_uses_first_element() -> None:
    rng = np.random.default_rng(14)
    n = 12
    specs = [("x", FLOAT32, 0, 2), ("y", INT16, 8, 3), ("z", FLOAT64, 14, 1)]
    specs.append(("intensity", UINT8, 22, 4))
    values = {
        "x": _values(FLOAT32, (n, 2), rng),
        "y": _values(INT16, (n, 3), rng),
        "z": _values(FLOAT64, (n,), rng),
        "intensity": _values(UINT8, (n, 4), rng),
    }
    data, layout = _pack(specs, 26, values, width=n)
    result = decode_points(data, layout)
    np.testing.assert_array_equal(result.points, _expected(values, "intensity"))
    assert not np.array_equal(result.points[:, 0], values["x"][:, 1])


def test_nonfinite_points_dropped_and_counted_in_organised_cloud() -> None:
    rng = np.random.default_rng(15)
    width, height = 6, 4
    n = width * height
    values = {a: _values(FLOAT32, (n,), rng) for a in ("x", "y", "z", "intensity")}
    values["x"][[0, 5, 13]] = np.nan
    values["y"][[5, 7]] = np.inf
    values["z"][[20]] = -np.inf
    values["intensity"][[1, 2]] = np.nan  # kept: only xyz decides
    specs = [*_xyz_specs(FLOAT32), ("intensity", FLOAT32, 12, 1)]
    data, layout = _pack(specs, 20, values, width=width, height=height, row_pad=4)
    result = decode_points(data, layout)
    _assert_contract(result)
    assert result.dropped_nonfinite == 5  # rows 0, 5, 7, 13, 20
    assert result.total_points == 24 and result.points.shape == (19, 4)
    keep = np.ones(n, bool)
    keep[[0, 5, 7, 13, 20]] = False
    expected = np.stack([values[k] for k in ("x", "y", "z", "intensity")], axis=1)[keep]
    np.testing.assert_array_equal(result.points, expected)  # NaN intensity compares equal
    assert np.isnan(result.points[:, 3]).sum() == 2


def test_origin_points_are_no_returns_only_in_organised_clouds() -> None:
    rng = np.random.default_rng(16)
    n = 12
    values = {a: _values(FLOAT32, (n,), rng) for a in ("x", "y", "z")}
    for axis in ("x", "y", "z"):
        values[axis][[2, 9]] = 0.0  # what ouster-ros writes for a beam without a return
    values["x"][[4]] = 0.0  # one coordinate at zero is a real point
    organised, layout = _pack(_xyz_specs(FLOAT32), 12, values, width=4, height=3)
    result = decode_points(organised, layout)
    assert result.dropped_no_return == 2 and result.dropped_nonfinite == 0
    assert result.points.shape == (10, 3) and result.total_points == 12
    flat, layout = _pack(_xyz_specs(FLOAT32), 12, values, width=12)
    kept = decode_points(flat, layout)
    assert kept.dropped_no_return == 0 and kept.points.shape == (12, 3)


def test_float64_beyond_float32_range_counts_as_nonfinite() -> None:
    values = {"x": np.array([1.0, 1e300]), "y": np.array([2.0, 0.0]), "z": np.array([3.0, 0.0])}
    data, layout = _pack(_xyz_specs(FLOAT64), 24, values, width=2)
    result = decode_points(data, layout)
    assert result.dropped_nonfinite == 1
    np.testing.assert_array_equal(result.points, [[1.0, 2.0, 3.0]])


@pytest.mark.parametrize(("width", "height"), [(0, 1), (0, 0), (10, 0), (0, 5)])
def test_empty_cloud(width: int, height: int) -> None:
    fields = (*(PointField(a, 4 * k, FLOAT32) for k, a in enumerate("xyz")),)
    with_i = (*fields, PointField("intensity", 12, FLOAT32))
    for flds, ncol in ((fields, 3), (with_i, 4)):
        result = decode_points(b"", CloudLayout(flds, 16, 16 * width, width, height))
        assert result.points.shape == (0, ncol)
        assert result.points.dtype == np.float32
        assert result.total_points == 0 and result.dropped_nonfinite == 0


def test_empty_cloud_still_needs_xyz() -> None:
    with pytest.raises(PointCloudLayoutError, match="missing field"):
        decode_points(b"", CloudLayout((PointField("x", 0, FLOAT32),), 4, 0, 0, 1))


def test_output_is_a_copy_not_a_view_of_the_input() -> None:
    values = {a: np.arange(4, dtype=np.float32) + k for k, a in enumerate("xyz")}
    data, layout = _pack(_xyz_specs(FLOAT32), 12, values, width=4)
    buf = bytearray(data)
    result = decode_points(buf, layout)
    before = result.points.copy()
    buf[:] = b"\xff" * len(buf)
    np.testing.assert_array_equal(result.points, before)
    assert result.points.base is None or result.points.base is not buf


def test_memoryview_and_bytearray_inputs() -> None:
    rng = np.random.default_rng(16)
    values = {a: _values(FLOAT32, (9,), rng) for a in "xyz"}
    data, layout = _pack(_xyz_specs(FLOAT32), 16, values, width=9)
    expected = _expected(values, None)
    for buf in (memoryview(data), bytearray(data), np.frombuffer(data, np.uint8)):
        np.testing.assert_array_equal(decode_points(buf, layout).points, expected)  # type: ignore[arg-type]


def test_single_row_accepts_data_without_trailing_row_padding() -> None:
    rng = np.random.default_rng(17)
    n = 8
    values = {a: _values(FLOAT32, (n,), rng) for a in "xyz"}
    full, layout = _pack(_xyz_specs(FLOAT32), 12, values, width=n, row_pad=20)
    assert len(full) == layout.row_step == n * 12 + 20
    expected = _expected(values, None)
    np.testing.assert_array_equal(decode_points(full, layout).points, expected)
    np.testing.assert_array_equal(decode_points(full[: n * 12], layout).points, expected)


def _good_layout(**changes: Any) -> tuple[bytes, CloudLayout]:
    fields = tuple(PointField(a, 4 * k, FLOAT32) for k, a in enumerate("xyz"))
    base: dict[str, Any] = {
        "fields": fields,
        "point_step": 16,
        "row_step": 64,
        "width": 4,
        "height": 2,
        "is_bigendian": False,
    }
    base.update(changes)
    return bytes(128), CloudLayout(**base)


def _fields(*specs: tuple[str, int, int, int]) -> tuple[PointField, ...]:
    return tuple(PointField(n, o, d, c) for n, o, d, c in specs)


XYZ_OK = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]


@pytest.mark.parametrize(
    ("data", "changes", "message"),
    [
        (None, {"fields": _fields(*XYZ_OK[:2])}, r"missing field 'z'"),
        (None, {"fields": _fields(XYZ_OK[1])}, r"missing fields 'x', 'z'"),
        (bytes(127), {}, r"data is 127 bytes, expected 128"),
        (bytes(129), {}, r"data is 129 bytes, expected 128"),
        (bytes(0), {}, r"data is 0 bytes, expected 128"),
        (None, {"fields": _fields(*XYZ_OK[:2], ("z", 14, FLOAT32, 1))}, r"'z'.*past point_step"),
        (None, {"fields": _fields(*XYZ_OK[:2], ("z", 12, FLOAT64, 1))}, r"'z'.*past point_step"),
        (None, {"fields": _fields(*XYZ_OK[:2], ("z", 8, FLOAT32, 3))}, r"12 bytes.*point_step"),
        (None, {"fields": _fields(*XYZ_OK, ("t", 15, UINT16, 1))}, r"'t'.*past point_step"),
        (None, {"fields": _fields(*XYZ_OK[:2], ("z", 8, 9, 1))}, r"unknown datatype 9"),
        (None, {"fields": _fields(*XYZ_OK[:2], ("z", 8, 0, 1))}, r"unknown datatype 0"),
        (None, {"fields": _fields(*XYZ_OK, ("pad", 12, 42, 1))}, r"'pad'.*unknown datatype 42"),
        (None, {"fields": _fields(*XYZ_OK[:2], ("z", 8, FLOAT32, 0))}, r"count 0"),
        (None, {"fields": _fields(*XYZ_OK[:2], ("z", -4, FLOAT32, 1))}, r"negative offset"),
        (None, {"fields": _fields(*XYZ_OK, ("x", 12, FLOAT32, 1))}, r"'x' appears 2 times"),
        (None, {"row_step": 60}, r"row_step 60 is smaller than width\*point_step 64"),
        (bytes(0), {"point_step": 0, "row_step": 0}, r"point_step 0"),
        (None, {"width": -4}, r"width -4 is negative"),
        (None, {"height": -2, "width": -4}, r"negative"),
        (bytes(120), {"row_step": 64, "width": 3}, r"expected 128"),  # rows padded, data not
        (None, {"width": "4"}, r"width is not an integer"),
        (None, {"fields": (SimpleNamespace(name=3, offset=0, datatype=7, count=1),)}, "name"),
        (None, {"fields": 5}, r"fields is not a sequence"),
    ],
)
def test_bad_layouts_raise_layout_error(
    data: bytes | None, changes: dict[str, Any], message: str
) -> None:
    good_data, layout = _good_layout(**changes)
    with pytest.raises(PointCloudLayoutError, match=message) as info:
        decode_points(good_data if data is None else data, layout)
    assert "\n" not in str(info.value)
    assert isinstance(info.value, MessageDecodeError)


def test_data_length_message_names_both_accepted_sizes() -> None:
    fields = _fields(*XYZ_OK)
    with pytest.raises(PointCloudLayoutError, match=r"expected 100 .* or 48"):
        decode_points(bytes(50), CloudLayout(fields, 12, 100, 4, 1))


@pytest.mark.parametrize("data", [12345, "not bytes", [1, 2, 300], None])
def test_non_buffer_data_raises_layout_error(data: Any) -> None:
    _, layout = _good_layout()
    with pytest.raises(PointCloudLayoutError, match="data"):
        decode_points(data, layout)


def test_sequence_of_byte_values_is_accepted() -> None:
    values = {"x": np.array([1.5], np.float32), "y": np.array([2.0]), "z": np.array([-3.0])}
    data, layout = _pack(_xyz_specs(FLOAT32), 12, values, width=1)
    result = decode_points(list(data), layout)  # type: ignore[arg-type]
    np.testing.assert_array_equal(result.points, [[1.5, 2.0, -3.0]])


# --------------------------------------------------------------------------- properties


@st.composite
def valid_clouds(draw: st.DrawFn) -> tuple[bytes, CloudLayout, np.ndarray]:
    """Random valid layout + data, packed field by field with struct; returns the reference."""
    big = draw(st.booleans())
    names = ["x", "y", "z"]
    names += draw(st.sampled_from([[], ["intensity"], ["i"], ["i", "intensity"]]))
    names += draw(st.lists(st.sampled_from(["ring", "t", "rgb"]), max_size=2, unique=True))
    order = draw(st.permutations(names))
    specs: list[Spec] = []
    offset = 0
    for name in order:
        offset += draw(st.integers(0, 3))
        code = draw(st.sampled_from(sorted(POINTFIELD_DTYPES)))
        count = draw(st.integers(1, 3))
        specs.append((name, code, offset, count))
        offset += SIZES[code] * count
    point_step = offset + draw(st.integers(0, 5))
    width = draw(st.integers(0, 7))
    height = draw(st.integers(0, 4))
    row_step = width * point_step + draw(st.integers(0, 9))
    tight = height == 1 and draw(st.booleans())
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    raw = bytearray(rng.bytes(height * row_step))
    endian = ">" if big else "<"
    intensity = "intensity" if "intensity" in names else ("i" if "i" in names else None)
    wanted = ["x", "y", "z"] + ([intensity] if intensity else [])
    first: dict[str, list[float]] = {name: [] for name in wanted}
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            for name, code, off, count in specs:
                char = STRUCT_CHARS[code]
                if char in "fd":
                    pool = [0.0, -1.5, 1e-3, 3.0e38, math.nan, math.inf, -math.inf]
                    vals = [
                        float(np.float32(v)) if char == "f" else v
                        for v in (
                            pool[int(k)] if rng.random() < 0.2 else float(rng.normal() * 100)
                            for k in rng.integers(0, len(pool), count)
                        )
                    ]
                    if char == "d" and rng.random() < 0.05:
                        vals[0] = 1e300  # finite float64, not representable as float32
                else:
                    bits = SIZES[code] * 8
                    lo, hi = (
                        (0, 2**bits - 1)
                        if char.isupper()
                        else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
                    )
                    vals = [int(v) for v in rng.integers(lo, hi, count, endpoint=True)]
                struct.pack_into(endian + char * count, raw, base + off, *vals)
                if name in first:
                    first[name].append(vals[0])
    with np.errstate(over="ignore"):
        ref = np.array([first[n] for n in wanted], dtype=np.float64).T.astype(np.float32)
    ref = ref.reshape(-1, len(wanted))
    ref = ref[np.isfinite(ref[:, :3]).all(axis=1)]
    layout = CloudLayout(
        fields=tuple(PointField(n, o, c, k) for n, c, o, k in specs),
        point_step=point_step,
        row_step=row_step,
        width=width,
        height=height,
        is_bigendian=big,
    )
    data = bytes(raw[: width * point_step]) if tight else bytes(raw)
    return data, layout, ref


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_clouds())
def test_property_valid_layouts_round_trip(cloud: tuple[bytes, CloudLayout, np.ndarray]) -> None:
    data, layout, ref = cloud
    result = decode_points(data, layout)
    _assert_contract(result)
    assert result.total_points == layout.width * layout.height
    assert result.points.shape == ref.shape
    np.testing.assert_array_equal(result.points, ref)


_INTS = st.one_of(st.integers(-3, 48), st.integers(-(2**70), 2**70))


@st.composite
def garbage_clouds(draw: st.DrawFn) -> tuple[Any, CloudLayout]:
    """Arbitrary headers and bytes, or a valid cloud with one thing broken."""
    if draw(st.booleans()):
        data, layout, _ = draw(valid_clouds())
        what = draw(st.sampled_from(["data", "width", "height", "row", "point", "field"]))
        delta = draw(st.integers(-5, 5))
        if what == "data":
            data = data[: max(0, len(data) + delta)] + bytes(max(0, delta))
        elif what == "width":
            layout = CloudLayout(
                layout.fields,
                layout.point_step,
                layout.row_step,
                layout.width + delta,
                layout.height,
                layout.is_bigendian,
            )
        elif what == "height":
            layout = CloudLayout(
                layout.fields,
                layout.point_step,
                layout.row_step,
                layout.width,
                layout.height + delta,
                layout.is_bigendian,
            )
        elif what == "row":
            layout = CloudLayout(
                layout.fields,
                layout.point_step,
                layout.row_step + delta,
                layout.width,
                layout.height,
                layout.is_bigendian,
            )
        elif what == "point":
            layout = CloudLayout(
                layout.fields,
                layout.point_step + delta,
                layout.row_step,
                layout.width,
                layout.height,
                layout.is_bigendian,
            )
        else:
            k = draw(st.integers(0, len(layout.fields) - 1))
            f = layout.fields[k]
            broken = PointField(
                f.name,
                f.offset + delta,
                f.datatype + draw(st.integers(-1, 1)),
                f.count + draw(st.integers(-1, 1)),
            )
            layout = CloudLayout(
                (*layout.fields[:k], broken, *layout.fields[k + 1 :]),
                layout.point_step,
                layout.row_step,
                layout.width,
                layout.height,
                layout.is_bigendian,
            )
        return data, layout
    fields = draw(
        st.lists(
            st.builds(
                PointField,
                name=st.sampled_from(["x", "y", "z", "intensity", "i", "q"]),
                offset=_INTS,
                datatype=st.integers(-1, 10),
                count=st.integers(-1, 4),
            ),
            max_size=6,
        )
    )
    layout = CloudLayout(
        fields=tuple(fields),
        point_step=draw(_INTS),
        row_step=draw(st.one_of(_INTS, st.integers(0, 400))),
        width=draw(_INTS),
        height=draw(st.integers(-2, 5)),
        is_bigendian=draw(st.booleans()),
    )
    return draw(st.binary(max_size=400)), layout


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(garbage_clouds())
def test_property_garbage_only_raises_layout_error(case: tuple[Any, CloudLayout]) -> None:
    data, layout = case
    try:
        result = decode_points(data, layout)
    except PointCloudLayoutError as exc:
        assert str(exc) and "\n" not in str(exc)
    else:
        _assert_contract(result)
        assert result.total_points == layout.width * layout.height
        assert result.total_points * layout.point_step <= len(data)  # never sized by the header


# --------------------------------------------------------------------------- ROS messages

ROS2_POINTCLOUD2 = """\
std_msgs/Header header
uint32 height
uint32 width
sensor_msgs/PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""


def _sample_cloud() -> tuple[bytes, CloudLayout, np.ndarray]:
    """An organised, padded, mixed-type cloud with a NaN, shared by the container tests."""
    rng = np.random.default_rng(21)
    width, height = 7, 3
    n = width * height
    specs = [("x", FLOAT32, 0, 1), ("y", FLOAT32, 4, 1), ("z", FLOAT64, 9, 1)]
    specs += [("intensity", UINT16, 17, 1), ("ring", UINT8, 19, 1)]
    values = {s[0]: _values(s[1], (n,), rng) for s in specs}
    values["x"][4] = np.nan
    data, layout = _pack(specs, 22, values, width=width, height=height, row_pad=6)
    return data, layout, _expected(values, "intensity")


def _ros_fields(layout: CloudLayout) -> list[dict[str, Any]]:
    return [
        {"name": f.name, "offset": f.offset, "datatype": f.datatype, "count": f.count}
        for f in layout.fields
    ]


def _read_decoded(path: Path, factory: Any) -> Iterator[tuple[str, Any]]:
    with path.open("rb") as fh:
        for _, channel, _, msg in make_reader(
            fh, decoder_factories=[factory]
        ).iter_decoded_messages():
            yield channel.topic, msg


def test_ros2_pointcloud2_through_mcap(tmp_path: Path) -> None:
    from mcap_ros2.decoder import DecoderFactory
    from mcap_ros2.writer import Writer

    data, layout, expected = _sample_cloud()
    path = tmp_path / "ros2.mcap"
    with path.open("wb") as fh:
        writer = Writer(fh)
        schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", ROS2_POINTCLOUD2)
        message = {
            "header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "lidar"},
            "height": layout.height,
            "width": layout.width,
            "fields": _ros_fields(layout),
            "is_bigendian": False,
            "point_step": layout.point_step,
            "row_step": layout.row_step,
            "data": data,
            "is_dense": False,
        }
        writer.write_message("/points", schema, message, log_time=10)
        writer.finish()
    messages = list(_read_decoded(path, DecoderFactory()))
    assert len(messages) == 1
    msg = messages[0][1]
    assert layout_from_pointcloud2(msg) == layout
    result = decode_pointcloud2(msg)
    _assert_contract(result)
    assert result.dropped_nonfinite == 1
    np.testing.assert_array_equal(result.points, expected)


def test_ros1_pointcloud2_through_mcap(tmp_path: Path) -> None:
    from mcap_ros1._vendor.genpy import dynamic  # the genpy copy mcap_ros1 itself decodes with
    from mcap_ros1.decoder import DecoderFactory
    from mcap_ros1.writer import Writer

    types = dynamic.generate_dynamic("sensor_msgs/PointCloud2", ROS1_POINTCLOUD2)
    cloud_cls, field_cls = types["sensor_msgs/PointCloud2"], types["sensor_msgs/PointField"]
    data, layout, expected = _sample_cloud()
    msg_out = cloud_cls()
    msg_out.header.frame_id = "lidar"
    msg_out.height, msg_out.width = layout.height, layout.width
    msg_out.fields = [field_cls(**f) for f in _ros_fields(layout)]
    msg_out.is_bigendian = False
    msg_out.point_step, msg_out.row_step = layout.point_step, layout.row_step
    msg_out.data = data
    msg_out.is_dense = False
    path = tmp_path / "ros1.mcap"
    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.write_message("/points", msg_out, log_time=10)
        writer.finish()
    messages = list(_read_decoded(path, DecoderFactory()))
    assert len(messages) == 1
    msg = messages[0][1]
    assert msg.header.frame_id == "lidar"
    result = decode_pointcloud2(msg)
    assert result.dropped_nonfinite == 1
    np.testing.assert_array_equal(result.points, expected)


def test_duck_typed_pointcloud2_with_numpy_ints() -> None:
    data, layout, expected = _sample_cloud()
    msg = SimpleNamespace(
        height=np.uint32(layout.height),
        width=np.uint32(layout.width),
        fields=[
            SimpleNamespace(
                name=f.name,
                offset=np.uint32(f.offset),
                datatype=np.uint8(f.datatype),
                count=np.uint32(f.count),
            )
            for f in layout.fields
        ],
        is_bigendian=0,
        point_step=np.uint32(layout.point_step),
        row_step=np.uint32(layout.row_step),
        data=np.frombuffer(data, np.uint8),
    )
    np.testing.assert_array_equal(decode_pointcloud2(msg).points, expected)


def test_pointcloud2_missing_attribute_is_layout_error() -> None:
    msg = SimpleNamespace(height=1, width=0, fields=[], is_bigendian=False, point_step=0, data=b"")
    with pytest.raises(PointCloudLayoutError, match="row_step"):
        decode_pointcloud2(msg)


# --------------------------------------------------------------------------- foxglove

# foxglove NumericType differs from ROS:
# UNKNOWN=0 UINT8=1 INT8=2 UINT16=3 INT16=4 UINT32=5 INT32=6 FLOAT32=7 FLOAT64=8
FOX_UINT8, FOX_INT8, FOX_UINT16, FOX_INT16, FOX_FLOAT32, FOX_FLOAT64 = 1, 2, 3, 4, 7, 8


def _rotate(q: tuple[float, float, float, float], v: np.ndarray) -> np.ndarray:
    """Rotate row vectors by unit quaternion (x, y, z, w): v + 2w(q×v) + 2q×(q×v)."""
    qv = np.array(q[:3])
    cross = np.cross(qv, v)
    return v + 2.0 * q[3] * cross + 2.0 * np.cross(qv, cross)


def _fox_cloud() -> tuple[bytes, list[tuple[str, int, int]], np.ndarray]:
    """Little-endian packed points: x f4, y f4, z f8, intensity u1, int8 flag; stride 22."""
    rng = np.random.default_rng(31)
    n = 40
    sdt = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "flag"],
            "formats": ["<f4", "<f4", "<f8", "u1", "i1"],
            "offsets": [0, 4, 8, 17, 18],
            "itemsize": 22,
        }
    )
    arr = np.zeros(n, sdt)
    for a in "xyz":
        arr[a] = rng.standard_normal(n) * 20
    arr["intensity"] = rng.integers(0, 256, n)
    arr["flag"] = -3
    arr["y"][6] = np.nan
    fields = [("x", 0, FOX_FLOAT32), ("y", 4, FOX_FLOAT32), ("z", 8, FOX_FLOAT64)]
    fields += [("intensity", 17, FOX_UINT8), ("flag", 18, FOX_INT8)]
    ref = np.stack([arr[k].astype(np.float32) for k in ("x", "y", "z", "intensity")], axis=1)
    return arr.tobytes(), fields, ref[np.isfinite(ref[:, :3]).all(axis=1)]


POSE_Q = (0.1, -0.3, 0.5, 0.8)  # not normalised on purpose
POSE_T = (10.0, -2.0, 0.5)


def _posed(ref: np.ndarray, q: tuple[float, float, float, float]) -> np.ndarray:
    norm = math.sqrt(sum(c * c for c in q))
    unit = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
    out = ref.copy()
    out[:, :3] = (_rotate(unit, ref[:, :3].astype(np.float64)) + np.array(POSE_T)).astype(
        np.float32
    )
    return out


def test_foxglove_protobuf_through_mcap_with_pose(tmp_path: Path) -> None:
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from mcap_protobuf.decoder import DecoderFactory
    from mcap_protobuf.writer import Writer

    data, fields, ref = _fox_cloud()

    def make(with_pose: bool) -> Any:
        msg = PointCloud(frame_id="lidar", point_stride=22, data=data)
        msg.timestamp.FromNanoseconds(1_000_000_123)
        for name, offset, ftype in fields:
            msg.fields.append(PackedElementField(name=name, offset=offset, type=ftype))
        if with_pose:
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = POSE_T
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = POSE_Q
        return msg

    path = tmp_path / "fox.mcap"
    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.write_message("/posed", make(True), log_time=1)
        writer.write_message("/unposed", make(False), log_time=2)
        writer.finish()
    decoded = dict(_read_decoded(path, DecoderFactory()))
    assert set(decoded) == {"/posed", "/unposed"}

    plain = decode_foxglove_pointcloud(decoded["/unposed"])  # unset pose: all-zero quaternion
    _assert_contract(plain)
    assert plain.dropped_nonfinite == 1 and plain.total_points == 40
    np.testing.assert_array_equal(plain.points, ref)

    posed = decode_foxglove_pointcloud(decoded["/posed"])
    _assert_contract(posed)
    assert posed.columns == ("x", "y", "z", "intensity")
    np.testing.assert_allclose(posed.points, _posed(ref, POSE_Q), rtol=0, atol=2e-5)
    # The pose moved the points: not a silent no-op.
    assert np.abs(posed.points[:, :3] - ref[:, :3]).max() > 1.0
    # Distances between points are preserved by a rigid transform.
    np.testing.assert_allclose(
        np.linalg.norm(posed.points[1:, :3] - posed.points[:-1, :3], axis=1),
        np.linalg.norm(ref[1:, :3] - ref[:-1, :3], axis=1),
        rtol=1e-5,
        atol=1e-4,
    )


def _fox_json(data: bytes, fields: list[tuple[str, int, int]], names: bool) -> dict[str, Any]:
    type_names = {1: "UINT8", 2: "INT8", 3: "UINT16", 4: "INT16", 7: "FLOAT32", 8: "FLOAT64"}
    return {
        "timestamp": {"sec": 1, "nsec": 5},
        "frame_id": "lidar",
        "point_stride": 22,
        "fields": [
            {"name": n, "offset": o, "type": type_names[t] if names else t} for n, o, t in fields
        ],
        "data": base64.b64encode(data).decode("ascii"),
    }


@pytest.mark.parametrize("names", [True, False])
def test_foxglove_json_dict(names: bool) -> None:
    data, fields, ref = _fox_cloud()
    msg = json.loads(json.dumps(_fox_json(data, fields, names)))
    result = decode_foxglove_pointcloud(msg)  # no pose key at all
    np.testing.assert_array_equal(result.points, ref)

    msg["pose"] = {
        "position": dict(zip("xyz", POSE_T, strict=True)),
        "orientation": dict(zip("xyzw", POSE_Q, strict=True)),
    }
    posed = decode_foxglove_pointcloud(msg)
    np.testing.assert_allclose(posed.points, _posed(ref, POSE_Q), rtol=0, atol=2e-5)

    msg["pose"] = {
        "position": {"x": 0, "y": 0, "z": 0},
        "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
    }
    np.testing.assert_array_equal(decode_foxglove_pointcloud(msg).points, ref)


def test_foxglove_type_codes_are_not_ros_codes() -> None:
    # One byte 200: UINT8 (foxglove 1) reads 200, INT8 (foxglove 2) reads -56.
    point = struct.pack("<fffB", 1.0, 2.0, 3.0, 200)
    fields = [("x", 0, FOX_FLOAT32), ("y", 4, FOX_FLOAT32), ("z", 8, FOX_FLOAT32)]
    for ftype, expected in ((FOX_UINT8, 200.0), (FOX_INT8, -56.0)):
        msg = {
            "point_stride": 13,
            "fields": [{"name": n, "offset": o, "type": t} for n, o, t in fields]
            + [{"name": "intensity", "offset": 12, "type": ftype}],
            "data": point * 3,
        }
        result = decode_foxglove_pointcloud(msg)
        assert result.points.shape == (3, 4)
        assert (result.points[:, 3] == expected).all()
    # Bytes 11..12 are 0x40 (top byte of z=3.0f) and 200 (0xC8): 0xC840 as u16 / i16.
    for ftype, expected in ((FOX_UINT16, 51264.0), (FOX_INT16, -14272.0)):
        msg["fields"][-1] = {"name": "intensity", "offset": 11, "type": ftype}
        assert (decode_foxglove_pointcloud(msg).points[:, 3] == expected).all()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"data": "!!!not base64!!!"}, "base64"),
        ({"point_stride": 23}, r"not a multiple of point_stride 23"),
        ({"point_stride": 0}, r"point_stride 0"),
        ({"point_stride": -22}, r"negative"),
        ({"fields": [{"name": "x", "offset": 0, "type": 0}]}, r"unknown type 0"),
        ({"fields": [{"name": "x", "offset": 0, "type": "FLOAT128"}]}, r"unknown type"),
        ({"fields": [{"name": "x", "offset": 0, "type": 7}]}, r"missing fields 'y', 'z'"),
        ({"pose": {"position": {"x": "far"}}}, r"pose.position.x"),
        ({"pose": {"orientation": {"x": math.nan}}}, r"not finite"),
    ],
)
def test_foxglove_bad_messages(change: dict[str, Any], message: str) -> None:
    data, fields, _ = _fox_cloud()
    msg = _fox_json(data, fields, names=True)
    msg.update(change)
    with pytest.raises(PointCloudLayoutError, match=message):
        decode_foxglove_pointcloud(msg)


def test_foxglove_empty_cloud() -> None:
    msg = {
        "point_stride": 16,
        "fields": [{"name": a, "offset": 4 * k, "type": 7} for k, a in enumerate("xyz")],
        "data": "",
    }
    result = decode_foxglove_pointcloud(msg)
    assert result.points.shape == (0, 3) and result.total_points == 0


# --------------------------------------------------------------------------- real data


def _ros2_clouds(path: Path) -> Iterator[tuple[str, Any]]:
    from mcap_ros2.decoder import DecoderFactory

    for topic, msg in _read_decoded(path, DecoderFactory()):
        if hasattr(msg, "fields") and hasattr(msg, "point_step"):
            yield topic, msg


def _xyz_bytes(msg: Any) -> np.ndarray:
    """Independent xyz: slice the first 12 bytes of every record, reinterpret as <f4 triplets."""
    assert [f.name for f in msg.fields[:3]] == ["x", "y", "z"]
    assert all(f.datatype == FLOAT32 and f.offset == 4 * k for k, f in enumerate(msg.fields[:3]))
    rows = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.row_step)
    rows = rows[:, : msg.width * msg.point_step].reshape(-1, msg.point_step)
    return np.ascontiguousarray(rows[:, :12]).view("<f4").reshape(-1, 3)


@pytest.mark.parametrize(
    ("name", "min_points"),
    [
        ("nebula_real_sensor_scans.mcap", 5_000),
        ("nebula_velodyne_packets_decoded.mcap", 10_000),
        ("ouster_real_sensor_scans.mcap", 10_000),
        ("cloudini_real_cdr_pointcloud2.mcap", 50_000),
        ("kitti00_sessionA_first_pass.mcap", 100_000),
    ],
)
def test_real_clouds_decode(name: str, min_points: int) -> None:
    clouds = 0
    for topic, msg in _ros2_clouds(shared_path("data", "real", name)):
        result = decode_pointcloud2(msg)
        _assert_contract(result)
        clouds += 1
        assert result.total_points == msg.width * msg.height, topic
        assert min_points <= result.points.shape[0] <= 300_000, topic
        assert np.abs(result.points[:, :3]).max() < 1000.0, topic  # metres, not garbage
        ref = _xyz_bytes(msg)
        np.testing.assert_array_equal(result.points[:, :3], ref[np.isfinite(ref).all(axis=1)])
    assert clouds > 0


def test_real_ouster_organised_nan_counts() -> None:
    seen = 0
    for topic, msg in _ros2_clouds(shared_path("data", "real", "ouster_real_sensor_scans.mcap")):
        assert msg.height in (32, 128) and msg.width == 1024, topic
        # Count non-finite by bit pattern (exponent all ones), not with np.isfinite on floats.
        bits = _xyz_bytes(msg).view("<u4")
        nonfinite = int(((bits & 0x7F800000) == 0x7F800000).any(axis=1).sum())
        result = decode_pointcloud2(msg)
        assert nonfinite > 0, topic  # these scans do have missing returns
        assert result.dropped_nonfinite == nonfinite, topic
        assert result.points.shape[0] == msg.width * msg.height - nonfinite, topic
        assert result.columns == ("x", "y", "z"), topic  # reflectivity is not intensity
        seen += 1
    assert seen == 8


def test_real_cloudini_unaligned_layout() -> None:
    msgs = list(_ros2_clouds(shared_path("data", "real", "cloudini_real_cdr_pointcloud2.mcap")))
    assert len(msgs) == 1
    _, msg = msgs[0]
    assert msg.point_step == 26 and msg.width * msg.height == 64000
    assert ("timestamp", 18, FLOAT64) in [(f.name, f.offset, f.datatype) for f in msg.fields]
    records = list(struct.iter_unpack("<ffffHd", msg.data))  # x y z intensity ring timestamp
    ref = np.array([r[:4] for r in records], dtype=np.float32)
    ref = ref[np.isfinite(ref[:, :3]).all(axis=1)]
    result = decode_pointcloud2(msg)
    assert result.columns == ("x", "y", "z", "intensity")
    assert result.points.shape[0] == 64000 - result.dropped_nonfinite
    np.testing.assert_array_equal(result.points, ref)
    stamps = np.array([r[5] for r in records])
    assert np.isfinite(stamps).all()  # the unaligned float64 really is a field, not noise


def _read_pcd(path: Path) -> tuple[dict[str, list[str]], np.ndarray]:
    """Minimal PCD v0.7 reader (ascii and binary), only for the ground-truth comparison."""
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.index(b"\n", pos)
        line = raw[pos:end].decode("ascii").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        header[key] = rest
        if key == "DATA":
            break
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(header["FIELDS"]))]
    kinds = {"F": "f", "U": "u", "I": "i"}
    formats: list[Any] = []
    for size, kind, count in zip(header["SIZE"], header["TYPE"], counts, strict=True):
        fmt = "<" + kinds[kind] + size
        formats.append((fmt, (count,)) if count > 1 else fmt)
    dtype = np.dtype({"names": header["FIELDS"], "formats": formats})  # packed, no padding
    n = int(header["POINTS"][0])
    mode = header["DATA"][0]
    if mode == "binary":
        arr = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
        assert len(raw) - pos == n * dtype.itemsize, "trailing bytes after binary PCD data"
    elif mode == "ascii":
        table = np.loadtxt(raw[pos:].decode("ascii").splitlines(), ndmin=2)
        arr = np.zeros(n, dtype)
        col = 0
        for name, count in zip(header["FIELDS"], counts, strict=True):
            arr[name] = table[:, col] if count == 1 else table[:, col : col + count]
            col += count
    else:
        raise AssertionError(f"{path.name}: unsupported PCD DATA {mode}")
    return header, arr


def test_read_pcd_helper_ascii_and_binary(tmp_path: Path) -> None:
    head = "VERSION 0.7\nFIELDS x y z i\nSIZE 4 4 4 1\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 2\n"
    head += "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\n"
    (tmp_path / "a.pcd").write_text(head + "DATA ascii\n1.5 2 3 7\n-1 0 0.25 255\n")
    body = struct.pack("<fffBfffB", 1.5, 2, 3, 7, -1, 0, 0.25, 255)
    (tmp_path / "b.pcd").write_bytes((head + "DATA binary\n").encode() + body)
    for name in ("a.pcd", "b.pcd"):
        _, arr = _read_pcd(tmp_path / name)
        np.testing.assert_array_equal(arr["x"], [1.5, -1])
        np.testing.assert_array_equal(arr["z"], [3, 0.25])
        np.testing.assert_array_equal(arr["i"], [7, 255])


def _pcd_name(topic: str) -> str:
    """'/hesai/40p/points' -> 'hesai_40p.pcd'."""
    parts = topic.strip("/").split("/")
    assert parts[-1] == "points", topic
    return "_".join(parts[:-1]) + ".pcd"


def test_real_nebula_matches_driver_pcd_output() -> None:
    path = shared_path("data", "real", "nebula_real_sensor_scans.mcap")
    pcd_dir = shared_path("data", "real", "nebula-pcd")  # the driver's PCDs: the ground truth
    compared = []
    for topic, msg in _ros2_clouds(path):
        header, pcd = _read_pcd(pcd_dir / _pcd_name(topic))
        assert header["VERSION"] == ["0.7"], topic
        assert header["DATA"] == ["binary"], topic
        assert header["FIELDS"][:3] == ["x", "y", "z"], topic
        result = decode_pointcloud2(msg)
        assert result.total_points == pcd.shape[0], topic
        xyz = np.stack([pcd[a] for a in "xyz"], axis=1).astype(np.float32)
        finite = np.isfinite(xyz).all(axis=1)
        assert result.dropped_nonfinite == int((~finite).sum()), topic
        np.testing.assert_array_equal(result.points[:, :3], xyz[finite], err_msg=topic)
        if "intensity" in header["FIELDS"]:
            assert result.columns[-1] == "intensity"
            np.testing.assert_array_equal(result.points[:, 3], pcd["intensity"][finite])
        compared.append(topic)
    assert len(compared) == 12

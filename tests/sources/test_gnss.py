"""GNSS fixes read out of real MCAP logs: sorted, unusable fixes dropped, the covariance and
the antenna's lever arm kept, interpolation that refuses to bridge a gap, and a one-line error
naming the log for every way a log cannot give fixes."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from cvtstream.errors import SourceError
from cvtstream.sources.gnss import read_fixes
from cvtstream.sources.ros2_msgdefs import MSGDEFS
from cvtstream.sources.session_writer import SessionWriter

_T0 = 1_772_438_400 * 10**9
_LAT, _LON, _ALT = 48.1374, 11.5755, 520.0


def _fix(ns: int, lat: float, lon: float, *, status: int = 0, cov_type: int = 2) -> Any:
    sec, nsec = divmod(ns, 10**9)
    return {
        "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "gnss"},
        "status": {"status": status, "service": 1},
        "latitude": lat,
        "longitude": lon,
        "altitude": _ALT,
        "position_covariance": [0.25, 0, 0, 0, 0.36, 0, 0, 0, 1.0],
        "position_covariance_type": cov_type,
    }


def _static(parent: str, child: str, x: float, z: float) -> Any:
    return {
        "header": {"stamp": {"sec": _T0 // 10**9, "nanosec": 0}, "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": {"x": x, "y": 0.0, "z": z},
            "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
    }


def _log(path: Path, fixes: list[Any], *, statics: bool = True) -> Path:
    """A log as a recorder writes one: static transforms first, then fixes in time order."""
    with SessionWriter(path, frame_id="velodyne") as w:
        if statics:
            tf = {"transforms": [_static("base_link", "velodyne", 0.0, 1.7),
                                 _static("base_link", "gnss", 0.5, 1.9)]}  # fmt: skip
            w.write_message("/tf_static", "tf2_msgs/msg/TFMessage", tf, _T0)
        for msg in fixes:
            stamp = msg["header"]["stamp"]
            ns = stamp["sec"] * 10**9 + stamp["nanosec"]
            w.write_message("/gnss/fix", "sensor_msgs/msg/NavSatFix", msg, ns)
    return path


def test_fixes_come_sorted_with_sigmas_and_the_lever_arm(tmp_path: Path) -> None:
    msgs = [_fix(_T0 + k * 100_000_000, _LAT + k * 1e-6, _LON) for k in range(10)]
    msgs.insert(3, _fix(_T0 + 250_000_000, _LAT, _LON, status=-1))  # no fix: dropped
    msgs.insert(5, _fix(_T0 + 350_000_000, math.nan, _LON))  # not finite: dropped
    fixes = read_fixes(_log(tmp_path / "a.mcap", msgs), "/gnss/fix")
    assert len(fixes) == 10 and fixes.dropped == 2 and fixes.frame == "gnss"
    assert (np.diff(fixes.stamp_ns) > 0).all()
    np.testing.assert_allclose(fixes.geodetic[:, 0], _LAT + np.arange(10) * 1e-6)
    np.testing.assert_allclose(fixes.sigma_m, np.tile([0.5, 0.6, 1.0], (10, 1)))
    # velodyne at (0, 0, 1.7) on base_link, the antenna at (0.5, 0, 1.9): 0.5 ahead, 0.2 up.
    np.testing.assert_allclose(fixes.lever_arm("velodyne"), [0.5, 0.0, 0.2], atol=1e-12)
    np.testing.assert_allclose(fixes.lever_arm("/gnss"), [0.0, 0.0, 0.0])
    assert fixes.lever_arm("os_sensor") is None  # not in the static tree


def test_unknown_covariance_is_nan_and_no_statics_means_no_lever_arm(tmp_path: Path) -> None:
    msgs = [_fix(_T0 + k * 10**8, _LAT, _LON, cov_type=0) for k in range(3)]
    fixes = read_fixes(_log(tmp_path / "a.mcap", msgs, statics=False), "/gnss/fix")
    assert np.isnan(fixes.sigma_m).all()
    assert fixes.lever_arm("velodyne") is None


def test_interpolation_is_linear_and_never_bridges_a_gap(tmp_path: Path) -> None:
    stamps = [0, 100, 200, 1500, 1600]  # ms: a 1.3 s gap (a tunnel)
    msgs = [_fix(_T0 + ms * 10**6, _LAT + ms * 1e-8, _LON) for ms in stamps]
    fixes = read_fixes(_log(tmp_path / "a.mcap", msgs), "/gnss/fix")
    at = _T0 + np.array([-50, 0, 150, 200, 800, 1550, 1700]) * 10**6
    geo, sigma, ok = fixes.interpolate(at, max_gap_ns=10**9)
    assert ok.tolist() == [False, True, True, True, False, True, False]
    np.testing.assert_allclose(geo[ok, 0], _LAT + np.array([0, 150, 200, 1550]) * 1e-8)
    assert np.isnan(geo[~ok]).all() and np.isnan(sigma[~ok]).all()
    assert fixes.interpolate(at, max_gap_ns=2 * 10**9)[2][4]  # a looser bound bridges it


def test_every_way_a_log_cannot_give_fixes_is_one_line_naming_it(tmp_path: Path) -> None:
    good = _log(tmp_path / "good.mcap", [_fix(_T0, _LAT, _LON)])
    with pytest.raises(
        SourceError, match=r"good\.mcap: no topic /fix; its NavSatFix topics: /gnss/fix"
    ):
        read_fixes(good, "/fix")
    none = _log(tmp_path / "nofix.mcap", [_fix(_T0 + k, _LAT, _LON, status=-1) for k in range(4)])
    with pytest.raises(
        SourceError, match=r"nofix\.mcap: /gnss/fix holds 4 messages, none with a fix"
    ):
        read_fixes(none, "/gnss/fix")
    with pytest.raises(SourceError, match=r"gone\.mcap"):
        read_fixes(tmp_path / "gone.mcap", "/gnss/fix")
    cut = tmp_path / "cut.mcap"
    msgs = [_fix(_T0 + k * 10**8, _LAT, _LON) for k in range(2000)]
    data = _log(tmp_path / "whole.mcap", msgs).read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(SourceError, match=r"cut\.mcap: damaged while reading /gnss/fix") as err:
        read_fixes(cut, "/gnss/fix")
    assert "\n" not in str(err.value)


def test_a_fix_that_does_not_decode_is_dropped_not_the_log(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        schema = w.register_schema(
            "sensor_msgs/msg/NavSatFix", "ros2msg", MSGDEFS["sensor_msgs/msg/NavSatFix"].encode()
        )
        channel = w.register_channel("/gnss/fix", "cdr", schema)
        good = _log(tmp_path / "good.mcap", [_fix(_T0 + k * 10**8, _LAT, _LON) for k in range(3)])
        with good.open("rb") as g:
            raw = [m.data for _, _, m in make_reader(g).iter_messages(topics=["/gnss/fix"])]
        for k, data in enumerate(raw):
            w.add_message(channel, log_time=_T0 + k * 10**8, data=data, publish_time=_T0)
        w.add_message(
            channel, log_time=_T0 + 5 * 10**8, data=b"\x00\x01\x00\x00\x07", publish_time=_T0
        )
        w.finish()
    fixes = read_fixes(path, "/gnss/fix")
    assert len(fixes) == 3 and fixes.dropped == 1

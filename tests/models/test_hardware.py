"""CPU feature detection: flags from /proc/cpuinfo, a fallback elsewhere, bf16 only with AMX or
AVX512-BF16."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cvtstream import hardware

SPR = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse avx2 avx512f avx512_bf16 amx_bf16 amx_tile amx_int8

processor\t: 1
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse avx2 avx512f avx512_bf16 amx_bf16 amx_tile amx_int8
"""
SKYLAKE = "model name\t: Intel(R) Xeon(R) Gold 6130\nflags\t\t: fpu sse avx2 avx512f avx512bw\n"
COOPER = "model name\t: Intel(R) Xeon(R) Gold 6348H\nflags\t\t: avx2 avx512f avx512_bf16\n"
ZEN2 = "model name\t: AMD EPYC 7742\nflags\t\t: fpu sse avx2 fma\n"


def _features(tmp_path: Path, text: str) -> hardware.CpuFeatures:
    path = tmp_path / "cpuinfo"
    path.write_text(text)
    return hardware.read_features(path)


def test_amx_machine(tmp_path: Path) -> None:
    feats = _features(tmp_path, SPR)
    assert feats.source == "proc-cpuinfo"
    assert feats.model_name == "Intel(R) Xeon(R) Platinum 8480+"
    assert feats.amx and feats.avx512_bf16 and feats.native_bf16
    assert hardware.best_precision(feats) == "bf16"
    summary = feats.as_dict()
    assert summary["amx"] is True and "flags" not in summary


@pytest.mark.parametrize(
    ("text", "expected"), [(SKYLAKE, "fp32"), (COOPER, "bf16"), (ZEN2, "fp32")]
)
def test_bf16_only_with_hardware_support(tmp_path: Path, text: str, expected: str) -> None:
    feats = _features(tmp_path, text)
    assert not feats.amx
    assert hardware.best_precision(feats) == expected


def test_amx_tile_without_bf16_is_not_amx(tmp_path: Path) -> None:
    feats = _features(tmp_path, "flags\t: avx512f amx_tile amx_int8\n")
    assert feats.amx_tile and not feats.amx and not feats.native_bf16


def test_unreadable_cpuinfo_falls_back_to_torch(tmp_path: Path) -> None:
    feats = hardware.read_features(tmp_path / "missing")
    assert feats.source in ("torch", "none")
    assert isinstance(feats.native_bf16, bool)
    empty = _features(tmp_path, "processor\t: 0\n")  # no flags line: same fallback
    assert empty.source in ("torch", "none")


def test_detect_is_cached_and_monkeypatchable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "cpuinfo"
    path.write_text(SKYLAKE)
    monkeypatch.setattr(hardware, "CPUINFO_PATH", path)
    hardware.detect.cache_clear()
    try:
        assert hardware.detect().model_name == "Intel(R) Xeon(R) Gold 6130"
        path.write_text(SPR)
        assert not hardware.detect().amx  # cached
        assert hardware.best_precision() == "fp32"
    finally:
        hardware.detect.cache_clear()


def test_this_machine_is_detected() -> None:
    feats = hardware.detect()
    assert feats.logical_cpus >= 1
    if Path("/proc/cpuinfo").exists():
        assert feats.source == "proc-cpuinfo"


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this OS")
def test_threads_are_sized_by_the_cpus_the_process_may_use() -> None:
    # taskset or a container's cpuset: one CPU allowed of the machine's, one thread a worker
    code = (
        "import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})\n"
        "from cvtstream.engine.local import LocalEngine\n"
        "from cvtstream.engine.base import EngineSettings\n"
        "from cvtstream.hardware import usable_cpus\n"
        "from cvtstream.indexing.spec import IndexSpec\n"
        "spec = LocalEngine(EngineSettings(workers=1)).fit(IndexSpec(descriptor='scancontext'))\n"
        "print(usable_cpus(), spec.threads)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=True)  # fmt: skip
    assert done.stdout.split() == ["1", "1"]

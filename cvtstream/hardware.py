"""What this CPU can do, found out at run time: bf16 is only worth it where the silicon has it.

On Linux the kernel's ``/proc/cpuinfo`` flags are the truth (they also say the OS enabled AMX's
tile state); elsewhere torch's own cpuinfo probes stand in. Nothing is assumed: a machine whose
features cannot be read counts as having none, so the model falls back to fp32.
"""

from __future__ import annotations

import functools
import os
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from cvtstream.choices import ComputePrecision as Precision

#: Where the Linux flags come from; tests point this at a fixture file.
CPUINFO_PATH = Path("/proc/cpuinfo")


@dataclass(frozen=True)
class CpuFeatures:
    """The features the model stage cares about, and where they were read from."""

    model_name: str
    logical_cpus: int
    avx2: bool
    avx512f: bool
    avx512_bf16: bool
    amx_tile: bool
    amx_bf16: bool
    source: Literal["proc-cpuinfo", "torch", "none"]
    flags: frozenset[str] = field(default_factory=frozenset, repr=False)

    @property
    def amx(self) -> bool:
        """AMX usable for bf16 matmuls (both the tile unit and its bf16 instructions)."""
        return self.amx_tile and self.amx_bf16

    @property
    def native_bf16(self) -> bool:
        """bf16 arithmetic in hardware (AMX or AVX512-BF16), so bf16 is faster than fp32."""
        return self.amx or self.avx512_bf16

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly summary for metadata and benchmark reports (flags left out)."""
        out = asdict(self)
        out.pop("flags")
        out["amx"] = self.amx
        out["native_bf16"] = self.native_bf16
        return out


def _parse_cpuinfo(text: str) -> tuple[str, frozenset[str]]:
    """Model name and the flags of the first processor block (all cores carry the same)."""
    model = ""
    flags: frozenset[str] = frozenset()
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip().lower()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = frozenset(value.split())
    return model, flags


def _from_flags(model: str, flags: frozenset[str]) -> CpuFeatures:
    return CpuFeatures(
        model_name=model or platform.processor() or platform.machine(),
        logical_cpus=os.cpu_count() or 1,
        avx2="avx2" in flags,
        avx512f="avx512f" in flags,
        avx512_bf16="avx512_bf16" in flags,
        amx_tile="amx_tile" in flags,
        amx_bf16="amx_bf16" in flags,
        source="proc-cpuinfo",
        flags=flags,
    )


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity: taskset, a container's cpuset), which
    is what threads should be sized by; ``os.cpu_count`` counts the machine's."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


def _torch_probe(name: str) -> bool:
    """One of torch's private cpuinfo probes, or False where this torch has none."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        return False
    probe = getattr(torch.cpu, name, None)
    if probe is None:
        return False
    try:
        return bool(probe())
    except Exception:  # a probe that fails says nothing: count the feature as absent
        return False


def _from_torch() -> CpuFeatures:
    """Fallback off Linux: torch's cpuinfo probes, then its dispatch capability."""
    capability = ""
    try:
        import torch

        capability = str(torch.backends.cpu.get_cpu_capability())
    except Exception:
        capability = ""
    amx = _torch_probe("_is_amx_tile_supported")
    avx512 = _torch_probe("_is_avx512_supported") or capability.startswith("AVX512")
    known = bool(capability) or amx or avx512
    return CpuFeatures(
        model_name=platform.processor() or platform.machine(),
        logical_cpus=os.cpu_count() or 1,
        avx2=_torch_probe("_is_avx2_supported") or capability in ("AVX2", "AVX512"),
        avx512f=avx512,
        avx512_bf16=_torch_probe("_is_avx512_bf16_supported"),
        # torch's probe checks the tile unit; on the parts that have it, bf16 tiles come with it
        amx_tile=amx,
        amx_bf16=amx,
        source="torch" if known else "none",
    )


def read_features(cpuinfo: Path | None = None) -> CpuFeatures:
    """Detect without the cache: ``cpuinfo`` (default :data:`CPUINFO_PATH`) first, then torch."""
    path = CPUINFO_PATH if cpuinfo is None else cpuinfo
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return _from_torch()
    model, flags = _parse_cpuinfo(text)
    if not flags:
        return _from_torch()
    return _from_flags(model, flags)


@functools.lru_cache(maxsize=1)
def detect() -> CpuFeatures:
    """This machine's features, read once per process (``detect.cache_clear()`` to re-read)."""
    return read_features()


def best_precision(features: CpuFeatures | None = None) -> Precision:
    """bf16 where the CPU does bf16 in hardware (AMX or AVX512-BF16), fp32 everywhere else."""
    feats = detect() if features is None else features
    return "bf16" if feats.native_bf16 else "fp32"

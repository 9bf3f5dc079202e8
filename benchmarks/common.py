"""What every benchmark records beside its figures: the machine, the code, the load."""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from cvtstream import hardware

REPO = Path(__file__).resolve().parent.parent


def package_version(dist: str) -> str:
    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"


def _git(*args: str) -> str:
    try:
        proc = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=False)
    except OSError:
        return ""
    return proc.stdout.strip() if proc.returncode == 0 else ""


def code_version() -> dict[str, Any]:
    """Which code was measured: git HEAD, whether cvtstream/ differs from it, a hash of it."""
    digest = hashlib.sha256()
    for source in sorted((REPO / "cvtstream").rglob("*.py")):
        digest.update(source.relative_to(REPO).as_posix().encode() + b"\0" + source.read_bytes())
    return {
        "git_head": _git("rev-parse", "--short", "HEAD") or "unknown",
        "cvtstream_changed_vs_head": bool(_git("status", "--porcelain", "--", "cvtstream")),
        "cvtstream_sha256": digest.hexdigest()[:16],
    }


def machine(*packages: str, **extra: Any) -> dict[str, Any]:
    """CPU (model and the features the model benchmark cares about), cores, memory, load,
    Python and the versions of ``packages``; ``extra`` is added as it is."""
    feats = hardware.detect()
    try:
        mem_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError):
        mem_gb = float("nan")
    try:
        load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        load = "unknown"
    return {
        "cpu_model": feats.model_name,
        "amx": feats.amx,
        "avx512_bf16": feats.avx512_bf16,
        "cores": os.cpu_count(),
        "memory_gib": mem_gb,
        "load_average_at_start": load,
        "platform": platform.platform(),
        "python": platform.python_version(),
        **{name: package_version(name) for name in packages},
        "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M"),
        **code_version(),
        **extra,
    }

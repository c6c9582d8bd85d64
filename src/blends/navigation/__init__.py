"""Navigation core: Earth model, mechanization, error-state filters and smoothers.

The compiled kernels are cached by numba, which checks only each function's own file:
a kernel whose callee changed in another file would load stale machine code. The cache
therefore lives in a folder keyed by a hash of every kernel source file, so any edit to
any of them starts a fresh cache. A user's NUMBA_CACHE_DIR takes precedence.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

_KERNEL_FILES = ("earth.py", "mechanization.py", "error_model.py", "measurements.py",
                 "engine.py", "smoother_kernels.py")


def _kernel_cache_dir() -> Path:
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for name in _KERNEL_FILES:
        digest.update((here / name).read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "blends" / "numba" / digest.hexdigest()[:16]


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = str(_kernel_cache_dir())

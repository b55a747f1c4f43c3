"""Numba set-up shared by every kernel module: one cache per source version.

Numba invalidates a cached function only when its own file changes, not when a
kernel it inlines from another file does. Keying the cache directory on a hash
of every kernel source (each module importing this one) makes a stale cache impossible.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

_PACKAGE = Path(__file__).resolve().parent


def _source_hash() -> str:
    digest = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        source = path.read_bytes()
        if path.name == "_numba.py" or b"hydraulic_ftc._numba import" in source:
            digest.update(path.name.encode())
            digest.update(source)
    digest.update(numba.__version__.encode())
    return digest.hexdigest()[:16]


if "NUMBA_CACHE_DIR" not in os.environ:
    _base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    numba.config.CACHE_DIR = str(_base / "hydraulic_ftc" / f"numba-{_source_hash()}")

# error_model="numpy": a division by zero gives inf/nan, which the kernels test
# for and report as a status, instead of raising inside the control loop.
jit = numba.njit(cache=True, nogil=True, error_model="numpy")

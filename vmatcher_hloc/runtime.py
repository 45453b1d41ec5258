"""Process-wide settings that make CPU inference faster on small machines, applied by ``import
vmatcher_hloc`` (each only where the user has not chosen a value; ``VMATCHER_TUNE_PROCESS=0`` skips both).

- ``OMP_WAIT_POLICY=PASSIVE`` (before torch starts OpenMP): torch and numba each bring an OpenMP runtime;
  spinning idle workers starve each other on small CPUs and slow the forward down several times.
- glibc malloc: a fixed 32 MB mmap threshold and a 2 GB trim threshold (what ``MALLOC_MMAP_THRESHOLD_`` /
  ``MALLOC_TRIM_THRESHOLD_`` set), so the forward's freed activations stay in the heap and are reused
  instead of being returned to the kernel and page-faulted back in on every call (a few percent faster).
  The cost: the process keeps up to its peak heap after a forward instead of shrinking.
"""

from __future__ import annotations

import ctypes
import os
import sys

_M_TRIM_THRESHOLD = -1  # mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest dynamic threshold on 64-bit; larger blocks are mmapped anyway
TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int


def _enabled() -> bool:
    return os.environ.get("VMATCHER_TUNE_PROCESS", "1") != "0"


def set_omp_passive_wait() -> bool:
    """``OMP_WAIT_POLICY=PASSIVE`` unless set by the user or torch is already imported (too late then)."""
    if not _enabled() or "torch" in sys.modules or "OMP_WAIT_POLICY" in os.environ:
        return False
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return True


def tune_malloc() -> bool:
    """Pin glibc's mmap and trim thresholds (see the module docstring); False where nothing was changed:
    not glibc, opted out, or the user set either ``MALLOC_*_THRESHOLD_`` variable."""
    if (not _enabled() or not sys.platform.startswith("linux")
            or any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"))):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # glibc only (musl's mallopt ignores these)
        return False
    libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    mmap_set = libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    return bool(mmap_set) and bool(libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))

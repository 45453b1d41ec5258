"""Process settings applied by ``import vmatcher_hloc`` (vmatcher_hloc.runtime)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from vmatcher_hloc import runtime

PROBE = r"""
import ctypes, json, os
import numpy as np
import vmatcher_hloc

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                                      "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
before = libc.mallinfo2()
block = np.ones(24 << 20, np.uint8)  # 24 MB: above glibc's default dynamic mmap threshold at start-up
during = libc.mallinfo2()
del block
after = libc.mallinfo2()
print(json.dumps({"omp": os.environ.get("OMP_WAIT_POLICY"), "mmapped": during.hblkhd - before.hblkhd,
                  "free_in_heap_after": after.fordblks}))
"""


def _probe(**env: str) -> dict:
    ours = ("OMP_WAIT_POLICY", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "VMATCHER_TUNE_PROCESS")
    clean = {k: v for k, v in os.environ.items() if k not in ours}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True, text=True,
                         check=True, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _has_mallinfo2() -> bool:
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").mallinfo2  # noqa: B018 (glibc >= 2.33)
    except (OSError, AttributeError):
        return False
    return True


@pytest.mark.slow  # two fresh interpreters importing torch
@pytest.mark.skipif(not sys.platform.startswith("linux") or not _has_mallinfo2(), reason="needs glibc >= 2.33")
def test_import_keeps_large_freed_blocks_in_the_heap() -> None:
    tuned = _probe()
    assert tuned["omp"] == "PASSIVE"
    assert tuned["mmapped"] == 0  # served from the heap, not a fresh mmap
    assert tuned["free_in_heap_after"] >= 24 << 20  # freed, kept for reuse instead of trimmed
    untouched = _probe(VMATCHER_TUNE_PROCESS="0", OMP_WAIT_POLICY="ACTIVE")
    assert untouched["omp"] == "ACTIVE"
    assert _probe(OMP_WAIT_POLICY="ACTIVE")["omp"] == "ACTIVE"  # a user's own value survives the import


def test_user_settings_win(monkeypatch) -> None:
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "1000")
    assert runtime.tune_malloc() is False
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_")
    monkeypatch.setenv("VMATCHER_TUNE_PROCESS", "0")
    assert runtime.tune_malloc() is False and runtime.set_omp_passive_wait() is False
    monkeypatch.delenv("VMATCHER_TUNE_PROCESS")
    assert runtime.set_omp_passive_wait() is False  # torch is imported already: too late to matter

"""numba CPU kernel of the bf16 block stack (inference only): the fused residual add + RMSNorm of the
pre-norm blocks. Imported lazily by ``blocks.py``, which falls back to PyTorch when numba is missing or the
kernel fails. bf16 travels as its uint16 bits (numba has no bf16). A module-level kernel (not a closure) so
that numba's cache finds it again in the next process."""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import bf16_to_f32, f32_to_bf16, run_split


@njit(nogil=True, cache=True, boundscheck=False)
def add_rms_norm_rows(x, residual, weight, eps, out_residual, out, r0, r1):
    """Rows [r0, r1) of C: r = bf16(x) + residual; out = bf16(r * rsqrt(mean(r^2) + eps) * weight),
    rounded to nearest even like torch."""
    c = x.shape[1]
    for i in range(r0, r1):
        ss = np.float32(0.0)
        for k in range(c):
            v = bf16_to_f32(x[i, k]) + residual[i, k]
            out_residual[i, k] = v
            ss += v * v
        rstd = np.float32(1.0) / np.sqrt(ss / np.float32(c) + eps)
        for k in range(c):
            out[i, k] = f32_to_bf16(out_residual[i, k] * rstd * weight[k])


def add_rms_norm(x, residual, weight, eps, out_residual, out, threads: int) -> None:
    run_split(add_rms_norm_rows, x.shape[0], threads, x, residual, weight, eps, out_residual, out)


"""numba CPU kernel of the fine windows in bf16 (inference only). Imported lazily by ``fine.py``, which
falls back to the PyTorch path when numba is missing or the kernel fails."""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import bf16_to_f32, f32_to_bf16, run_split


@njit(nogil=True, cache=True, boundscheck=False)
def bilinear_windows_bf16(x, b_ids, row_ids, row_w, col_ids, col_w, out, m0, m1):
    """out[m, k, l] = sum over the 2 x 2 source pixels of row_w[m, k, a] col_w[m, l, c] x[b, row, col]:
    the windows of a bilinear up2 of ``x`` taken at given full-resolution rows / columns, for matches
    [m0, m1). x: (B, H, W, C) bf16 bits; row_ids / col_ids: (M, S, 2) source indices; row_w / col_w:
    (M, S, 2) float32 weights (0 for pixels in the zero padding); out: (M, S, S, C) bf16 bits.
    Accumulates in float32 and rounds once, as torch's bf16 up2 does."""
    size = row_ids.shape[1]
    channels = x.shape[3]
    for m in range(m0, m1):
        b = b_ids[m]
        for k in range(size):
            r0, r1 = row_ids[m, k, 0], row_ids[m, k, 1]
            u0, u1 = row_w[m, k, 0], row_w[m, k, 1]
            for l in range(size):
                c0, c1 = col_ids[m, l, 0], col_ids[m, l, 1]
                w00, w01, w10, w11 = u0 * col_w[m, l, 0], u0 * col_w[m, l, 1], u1 * col_w[m, l, 0], u1 * col_w[m, l, 1]
                for ch in range(channels):  # contiguous channels: vectorised
                    v = (w00 * bf16_to_f32(x[b, r0, c0, ch]) + w01 * bf16_to_f32(x[b, r0, c1, ch])
                         + w10 * bf16_to_f32(x[b, r1, c0, ch]) + w11 * bf16_to_f32(x[b, r1, c1, ch]))
                    out[m, k, l, ch] = f32_to_bf16(v)


def windows_bf16(x: np.ndarray, b_ids: np.ndarray, row_ids: np.ndarray, row_w: np.ndarray,
                 col_ids: np.ndarray, col_w: np.ndarray, out: np.ndarray, threads: int) -> None:
    run_split(bilinear_windows_bf16, len(b_ids), threads, x, b_ids, row_ids, row_w, col_ids, col_w, out)

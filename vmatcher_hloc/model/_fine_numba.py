"""numba CPU kernels of the fine stage (inference only): the fine windows (bf16 and float32) and the
stage-1 dual-softmax argmax. Imported lazily by ``fine.py``, which falls back to the PyTorch path when
numba is missing or a kernel fails."""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import load_f32, run_split, store_f32
from ._scan_numba import expf


@njit(nogil=True, cache=True, boundscheck=False)
def bilinear_windows(x, b_ids, row_ids, row_w, col_ids, col_w, out, m0, m1):
    """out[m, k, k2] = sum over the 2 x 2 source pixels of row_w[m, k, a] col_w[m, k2, c] x[b, row, col]:
    the windows of a bilinear up2 of ``x`` taken at given full-resolution rows / columns, for matches
    [m0, m1). x: (B, H, W, C) float32, or bf16 bits; row_ids / col_ids: (M, S, 2) source indices; row_w /
    col_w: (M, S, 2) float32 weights (0 for pixels in the zero padding); out: (M, S, S, C), x's type.
    Accumulates in float32 and rounds once, as torch's bf16 up2 does (bit for bit there; float32: 1-2 ulp
    from torch, whose vectorised sum order differs)."""
    size = row_ids.shape[1]
    channels = x.shape[3]
    for m in range(m0, m1):
        b = b_ids[m]
        for k in range(size):
            r0, r1 = row_ids[m, k, 0], row_ids[m, k, 1]
            u0, u1 = row_w[m, k, 0], row_w[m, k, 1]
            for k2 in range(size):
                c0, c1 = col_ids[m, k2, 0], col_ids[m, k2, 1]
                v0, v1 = col_w[m, k2, 0], col_w[m, k2, 1]
                w00, w01, w10, w11 = u0 * v0, u0 * v1, u1 * v0, u1 * v1
                for ch in range(channels):  # contiguous channels: vectorised
                    v = (w00 * load_f32(x[b, r0, c0, ch]) + w01 * load_f32(x[b, r0, c1, ch])
                         + w10 * load_f32(x[b, r1, c0, ch]) + w11 * load_f32(x[b, r1, c1, ch]))
                    store_f32(out, (m, k, k2, ch), v)


def windows(x: np.ndarray, b_ids: np.ndarray, row_ids: np.ndarray, row_w: np.ndarray,
            col_ids: np.ndarray, col_w: np.ndarray, out: np.ndarray, threads: int) -> None:
    run_split(bilinear_windows, len(b_ids), threads, x, b_ids, row_ids, row_w, col_ids, col_w, out)


@njit(nogil=True, cache=True, boundscheck=False)
def dual_softmax_argmax_rows(sim, scale, window, out, m0, m1):
    """Stage 1 for matches [m0, m1): with S = scale * sim[m], out[m] = argmax over (i, c) of
    softmax_i(S)[i, j(c)] * softmax_j(S)[i, j(c)], flattened as i * window^2 + c, where c runs over the
    central window x window crop of image 1's (window + 2)^2 padded pixels and j(c) is its padded index.
    First maximum wins, as torch.argmax. float32 throughout, with the kernel's exp (~1 ulp): near-ties
    (relative gaps below ~1e-6) can resolve differently from torch's softmax."""
    rows, cols = sim.shape[1], sim.shape[2]
    side = window + 2
    s = np.empty((rows, cols), np.float32)
    col_max = np.empty(cols, np.float32)
    col_inv = np.empty(cols, np.float32)
    e_col = np.empty((rows, cols), np.float32)
    e_row = np.empty((rows, cols), np.float32)
    row_inv = np.empty(rows, np.float32)
    conf = np.empty(window, np.float32)
    for m in range(m0, m1):
        for i in range(rows):
            for j in range(cols):
                s[i, j] = sim[m, i, j] * scale  # scale is 1 / C, a power of two: exact
        col_max[:] = s[0]
        for i in range(1, rows):
            for j in range(cols):
                col_max[j] = max(col_max[j], s[i, j])
        col_inv[:] = np.float32(0.0)
        for i in range(rows):  # separate loops so that each vectorises (a float sum in one would not)
            top = s[i, 0]
            for j in range(1, cols):
                top = max(top, s[i, j])
            for j in range(cols):
                e_col[i, j] = expf(s[i, j] - col_max[j])
                e_row[i, j] = expf(s[i, j] - top)
            for j in range(cols):
                col_inv[j] += e_col[i, j]
            total = np.float32(0.0)
            for j in range(cols):
                total += e_row[i, j]
            row_inv[i] = np.float32(1.0) / total
        for j in range(cols):
            col_inv[j] = np.float32(1.0) / col_inv[j]
        best = np.float32(-1.0)
        best_idx = 0
        for i in range(rows):
            for r in range(window):
                base = (r + 1) * side + 1
                for c in range(window):
                    conf[c] = (e_col[i, base + c] * col_inv[base + c]) * (e_row[i, base + c] * row_inv[i])
                for c in range(window):
                    if conf[c] > best:
                        best = conf[c]
                        best_idx = (i * window + r) * window + c
        out[m] = best_idx


def dual_softmax_argmax(sim: np.ndarray, scale: float, window: int, out: np.ndarray, threads: int) -> None:
    run_split(dual_softmax_argmax_rows, sim.shape[0], threads, sim, np.float32(scale), window, out)

"""numba CPU kernels of the fine stage (inference only): the fine windows (bf16 and float32) and the
stage-1 dual-softmax argmax. Imported lazily by ``fine.py``, which falls back to the PyTorch path when
numba is missing or a kernel fails."""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import load_f32, run_split, store_f32
from ._scan_numba import expf

# sums and maxima may be reordered (vectorised): the similarities are finite (NaNs are zeroed before)
_REDUCE = {"contract", "reassoc", "nsz", "nnan", "ninf"}
# conf is built as (2^63 p_col) (2^63 p_row) = 2^126 conf: the same bits and order where p_col p_row is a
# normal float, but without the subnormal products (p ~ 1e-20, common on peaked real windows) that x86
# computes ~100x slower
_TWO63 = np.float32(2.0 ** 63)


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


@njit(nogil=True, fastmath=_REDUCE, cache=True, boundscheck=False)
def dual_softmax_argmax_rows(sim, scale, window, out, m0, m1):
    """Stage 1 for matches [m0, m1): with S = scale * sim[m], out[m] = argmax over (i, c) of
    softmax_i(S)[i, j(c)] * softmax_j(S)[i, j(c)], flattened as i * window^2 + c, where c runs over the
    central window x window crop of image 1's (window + 2)^2 padded pixels and j(c) is its padded index.
    First maximum wins, as torch.argmax. float32 throughout, with the kernel's exp (~1 ulp) and vectorised
    (reordered) sums: near-ties (relative gaps below ~1e-6) can resolve differently from torch's softmax."""
    rows, cols = sim.shape[1], sim.shape[2]
    side = window + 2
    # padded column j -> its central-crop index, or -1 on the one-pixel border (masked to conf -1)
    crop_of = np.full(cols, -1, np.int64)
    inside = np.zeros(cols, np.float32)
    for r in range(window):
        for c in range(window):
            crop_of[(r + 1) * side + c + 1] = r * window + c
            inside[(r + 1) * side + c + 1] = np.float32(1.0)
    col_max = np.empty(cols, np.float32)
    col_inv = np.empty(cols, np.float32)
    e_col = np.empty((rows, cols), np.float32)
    e_row = np.empty((rows, cols), np.float32)
    row_inv = np.empty(rows, np.float32)
    conf = np.empty(cols, np.float32)
    for m in range(m0, m1):
        x = sim[m]  # (x - max) * scale = x * scale - max * scale exactly: scale is a power of two
        col_max[:] = x[0]
        for i in range(1, rows):
            for j in range(cols):
                col_max[j] = max(col_max[j], x[i, j])
        col_inv[:] = np.float32(0.0)
        for i in range(rows):
            top = x[i, 0]
            for j in range(cols):
                top = max(top, x[i, j])
            total = np.float32(0.0)
            for j in range(cols):
                e_row[i, j] = expf((x[i, j] - top) * scale)
                e_col[i, j] = expf((x[i, j] - col_max[j]) * scale)
                total += e_row[i, j]
                col_inv[j] += e_col[i, j]
            row_inv[i] = np.float32(1.0) / total
        for j in range(cols):
            col_inv[j] = np.float32(1.0) / col_inv[j]
        best = np.float32(-1.0)
        best_idx = 0
        for i in range(rows):
            inv = row_inv[i]
            top = np.float32(-1.0)
            for j in range(cols):
                conf[j] = ((e_col[i, j] * _TWO63) * col_inv[j]) * ((e_row[i, j] * _TWO63) * inv) * inside[j] + (
                    inside[j] - np.float32(1.0))
                top = max(top, conf[j])
            if top > best:  # a strictly larger maximum than earlier rows': its first position in the crop
                for j in range(cols):
                    if conf[j] == top:
                        best, best_idx = top, i * window * window + crop_of[j]
                        break
        out[m] = best_idx


def dual_softmax_argmax(sim: np.ndarray, scale: float, window: int, out: np.ndarray, threads: int) -> None:
    run_split(dual_softmax_argmax_rows, sim.shape[0], threads, sim, np.float32(scale), window, out)



@njit(nogil=True, cache=True, boundscheck=False)
def add_up2_rows(y, out, r0, r1):
    """out[p, q, :] += up2(y)[p, q, :] for the output rows [r0, r1): y (h, w, C) and out (2h, 2w, C) float32,
    channels innermost. up2 is torch's bilinear scale-2 resize (align_corners=False: source max(p / 2 - 1/4, 0),
    the next source clamped to the border), summed in torch's order (within 1 ulp of it)."""
    h, w, channels = y.shape
    for p in range(r0, r1):
        src = max((p + 0.5) * 0.5 - 0.5, 0.0)
        i0 = int(src)
        l1 = np.float32(src - i0)
        l0 = np.float32(1.0) - l1
        i1 = min(i0 + 1, h - 1)
        for q in range(2 * w):
            s = max((q + 0.5) * 0.5 - 0.5, 0.0)
            j0 = int(s)
            m1 = np.float32(s - j0)
            m0 = np.float32(1.0) - m1
            j1 = min(j0 + 1, w - 1)
            for c in range(channels):  # contiguous channels: vectorised
                out[p, q, c] += (l0 * (m0 * y[i0, j0, c] + m1 * y[i0, j1, c])
                                 + l1 * (m0 * y[i1, j0, c] + m1 * y[i1, j1, c]))


def add_up2(y: np.ndarray, out: np.ndarray, threads: int) -> None:
    run_split(add_up2_rows, out.shape[0], threads, y, out)

"""numba CPU kernels of the Winograd F(4x4, 3x3) convolution (inference only): the input and output
transforms around the 36 GEMMs that ``common.winograd_conv3x3`` runs in PyTorch. Channels are innermost
(NHWC, the CPU layout of the model), so every loop over channels is contiguous and vectorises.

Input transform, per 6 x 6 input tile d (zero outside the image): V = B^T d B. Output transform, per
4 x 4 output tile: Y = A^T M A + bias, then the activation. B^T and A^T are Lavin & Gray's matrices for the
points 0, +-1, +-2 (written out below; G, for the kernels, is in ``common.py``). The same six rows are
written out for both axes on purpose: helper calls writing through array arguments do not vectorise."""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import run_split

_FAST = {"contract", "nsz", "nnan", "ninf"}  # no reassociation: the transforms' sums keep their order

ACTIVATIONS = {"none": 0, "relu": 1, "leaky_relu": 2}


@njit(nogil=True, fastmath=_FAST, cache=True, boundscheck=False)
def input_tiles(x, v, tiles_w, row0, r0, r1):
    """Tile rows row0 + [r0, r1) of x (H, W, C) into v (36, tiles, C), tiles counted from row row0:
    v[6 a + b, t, :] = (B^T d_t B)[a, b].
    Each tile goes through local buffers (their loops over channels vectorise) before its 36 rows of v."""
    height, width, channels = x.shape
    d = np.empty((36, channels), np.float32)  # the tile, [6 i + j]
    h = np.empty((36, channels), np.float32)  # B^T d, [6 a + j]
    o = np.empty((36, channels), np.float32)  # B^T d B, [6 a + b]
    for r in range(r0, r1):
        ty = row0 + r
        for tx in range(tiles_w):
            y0, x0 = 4 * ty - 1, 4 * tx - 1
            for i in range(6):
                for j in range(6):
                    yy, xx = y0 + i, x0 + j
                    row = d[6 * i + j]
                    if 0 <= yy < height and 0 <= xx < width:
                        src = x[yy, xx]
                        for c in range(channels):
                            row[c] = src[c]
                    else:
                        row[:] = 0.0
            for j in range(6):  # B^T along the columns, then (below) the same six rows along the rows
                for c in range(channels):
                    a0, a1, a2 = d[j, c], d[6 + j, c], d[12 + j, c]
                    a3, a4, a5 = d[18 + j, c], d[24 + j, c], d[30 + j, c]
                    h[j, c] = 4.0 * a0 - 5.0 * a2 + a4
                    h[6 + j, c] = -4.0 * a1 - 4.0 * a2 + a3 + a4
                    h[12 + j, c] = 4.0 * a1 - 4.0 * a2 - a3 + a4
                    h[18 + j, c] = -2.0 * a1 - a2 + 2.0 * a3 + a4
                    h[24 + j, c] = 2.0 * a1 - a2 - 2.0 * a3 + a4
                    h[30 + j, c] = 4.0 * a1 - 5.0 * a3 + a5
            for k in range(0, 36, 6):
                for c in range(channels):
                    a0, a1, a2, a3, a4, a5 = h[k, c], h[k + 1, c], h[k + 2, c], h[k + 3, c], h[k + 4, c], h[k + 5, c]
                    o[k, c] = 4.0 * a0 - 5.0 * a2 + a4
                    o[k + 1, c] = -4.0 * a1 - 4.0 * a2 + a3 + a4
                    o[k + 2, c] = 4.0 * a1 - 4.0 * a2 - a3 + a4
                    o[k + 3, c] = -2.0 * a1 - a2 + 2.0 * a3 + a4
                    o[k + 4, c] = 2.0 * a1 - a2 - 2.0 * a3 + a4
                    o[k + 5, c] = 4.0 * a1 - 5.0 * a3 + a5
            t = r * tiles_w + tx
            for k in range(36):
                dst, src = v[k, t], o[k]
                for c in range(channels):
                    dst[c] = src[c]


@njit(nogil=True, fastmath=_FAST, cache=True, boundscheck=False)
def output_tiles(m, bias, y, tiles_w, act, slope, row0, r0, r1):
    """Tile rows row0 + [r0, r1) of m (36, tiles, Co) into y (H, W, Co): A^T M A + bias, then ``act``
    (0 none, 1 ReLU, 2 LeakyReLU with ``slope``), through local buffers as :func:`input_tiles`."""
    height, width, channels = y.shape
    g = np.empty((36, channels), np.float32)  # M, [6 a + b]
    h = np.empty((24, channels), np.float32)  # A^T M, [6 p + b]
    o = np.empty((16, channels), np.float32)  # A^T M A + bias, [4 p + q]
    for r in range(r0, r1):
        ty = row0 + r
        for tx in range(tiles_w):
            t = r * tiles_w + tx
            for k in range(36):
                dst, src = g[k], m[k, t]
                for c in range(channels):
                    dst[c] = src[c]
            for b in range(6):  # A^T along the columns, then (below) along the rows
                for c in range(channels):
                    m0, m1, m2 = g[b, c], g[6 + b, c], g[12 + b, c]
                    m3, m4, m5 = g[18 + b, c], g[24 + b, c], g[30 + b, c]
                    h[b, c] = m0 + m1 + m2 + m3 + m4
                    h[6 + b, c] = m1 - m2 + 2.0 * (m3 - m4)
                    h[12 + b, c] = m1 + m2 + 4.0 * (m3 + m4)
                    h[18 + b, c] = m1 - m2 + 8.0 * (m3 - m4) + m5
            for p in range(4):
                k = 6 * p
                for c in range(channels):
                    h0, h1, h2, h3, h4, h5 = h[k, c], h[k + 1, c], h[k + 2, c], h[k + 3, c], h[k + 4, c], h[k + 5, c]
                    o[4 * p, c] = h0 + h1 + h2 + h3 + h4 + bias[c]
                    o[4 * p + 1, c] = h1 - h2 + 2.0 * (h3 - h4) + bias[c]
                    o[4 * p + 2, c] = h1 + h2 + 4.0 * (h3 + h4) + bias[c]
                    o[4 * p + 3, c] = h1 - h2 + 8.0 * (h3 - h4) + h5 + bias[c]
            if act == 1:
                for k in range(16):
                    for c in range(channels):
                        o[k, c] = max(o[k, c], np.float32(0.0))
            elif act == 2:
                for k in range(16):
                    for c in range(channels):
                        o[k, c] = o[k, c] if o[k, c] >= 0 else o[k, c] * slope
            for p in range(min(4, height - 4 * ty)):
                for q in range(min(4, width - 4 * tx)):
                    dst, src = y[4 * ty + p, 4 * tx + q], o[4 * p + q]
                    for c in range(channels):
                        dst[c] = src[c]


def input_transform(x: np.ndarray, v: np.ndarray, tiles_w: int, row0: int, rows: int, threads: int) -> None:
    """:func:`input_tiles` for tile rows [row0, row0 + rows) of one (H, W, C) image, split over threads."""
    run_split(input_tiles, rows, threads, x, v, tiles_w, row0)


def output_transform(m: np.ndarray, bias: np.ndarray, y: np.ndarray, tiles_w: int, act: str, slope: float,
                     row0: int, rows: int, threads: int) -> None:
    """:func:`output_tiles` for tile rows [row0, row0 + rows) of one (H, W, Co) output, split over threads;
    ``act`` is none / relu / leaky_relu."""
    run_split(output_tiles, rows, threads, m, bias, y, tiles_w, ACTIVATIONS[act], np.float32(slope), row0)

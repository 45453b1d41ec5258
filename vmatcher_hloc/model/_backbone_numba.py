"""numba CPU kernel of the backbone's first block (inference only): the 3x3 stride-2 conv from the
grayscale image to 64 channels, with its folded BN bias and the ReLU. Imported lazily by ``backbone.py``,
which falls back to oneDNN when numba is missing or the kernel fails.

oneDNN runs this 1-channel conv at a few GFLOP/s (its kernels vectorise over input channels); here each
output pixel loads its 9 taps once and computes the 64 output channels vectorised, and the result is
written once, channels-last, in the dtype the next block consumes (float32, or bf16 under bf16 autocast).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import run_split, store_f32


@njit(nogil=True, cache=True, boundscheck=False)
def conv3x3_s2_relu_rows(padded, weight, bias, out, r0, r1):
    """out[b, i, j, :] = relu(bias + sum over dy, dx of padded[b, 2i + dy, 2j + dx] * weight[3 dy + dx, :])
    for the output rows r0 <= b * Ho + i < r1. padded: (B, H + 2, W + 2) float32 (the image with its zero
    padding); weight: (9, C) float32, tap-major; bias: (C,) float32; out: (B, Ho, Wo, C), float32 or bf16
    bits (rounded once from the float32 sum)."""
    rows, cols, channels = out.shape[1], out.shape[2], out.shape[3]
    for r in range(r0, r1):
        b, i = r // rows, r % rows
        for j in range(cols):
            y, x = 2 * i, 2 * j
            v0, v1, v2 = padded[b, y, x], padded[b, y, x + 1], padded[b, y, x + 2]
            v3, v4, v5 = padded[b, y + 1, x], padded[b, y + 1, x + 1], padded[b, y + 1, x + 2]
            v6, v7, v8 = padded[b, y + 2, x], padded[b, y + 2, x + 1], padded[b, y + 2, x + 2]
            for c in range(channels):  # contiguous channels: vectorised, the 9 taps in registers
                acc = (bias[c] + v0 * weight[0, c] + v1 * weight[1, c] + v2 * weight[2, c] + v3 * weight[3, c]
                       + v4 * weight[4, c] + v5 * weight[5, c] + v6 * weight[6, c] + v7 * weight[7, c]
                       + v8 * weight[8, c])
                store_f32(out, (b, i, j, c), max(acc, np.float32(0.0)))


def conv3x3_s2_relu(padded: np.ndarray, weight: np.ndarray, bias: np.ndarray, out: np.ndarray,
                    threads: int) -> None:
    run_split(conv3x3_s2_relu_rows, out.shape[0] * out.shape[1], threads, padded, weight, bias, out)

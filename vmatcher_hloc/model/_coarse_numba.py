"""numba CPU kernels of the blockwise coarse selection (inference only). Full mode: per block of float32
logits, the row logsumexps with the row-probability candidates, and the running column logsumexps. Opt:
per block of float32 or bf16 logits, the first row maxima and the running column maxima. One kernel pass
over the block replaces several PyTorch passes with their temporaries (full: max, shift, clamp, exp, sum
per direction, then a compare); the selection falls back to those when numba is missing or a kernel fails.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import load_f32, run_split
from ._scan_numba import _FLAGS, expf

_LANES = 16  # independent partial maxima / sums per row: vectorised reductions without reassociating float adds


@njit(inline="always", fastmath=_FLAGS, cache=True)
def row_maximum(row, lanes):
    """max of a float32 or bf16-bits row, over ``_LANES`` running maxima (``lanes`` is scratch)."""
    cols = len(row)
    body = cols - cols % _LANES
    top = load_f32(row[0])
    if body:
        for k in range(_LANES):
            lanes[k] = load_f32(row[k])
        for j0 in range(_LANES, body, _LANES):
            chunk = row[j0:j0 + _LANES]
            for k in range(_LANES):
                lanes[k] = max(lanes[k], load_f32(chunk[k]))
        for k in range(_LANES):
            top = max(top, lanes[k])
    for j in range(body, cols):
        top = max(top, load_f32(row[j]))
    return top


@njit(nogil=True, fastmath=_FLAGS, cache=True, boundscheck=False)
def row_stats_rows(sim, log_floor, row_lse, cand_j, cand_count, r0, r1):
    """Rows [r0, r1) of sim (R, S): row_lse[i] = logsumexp_j sim[i, j]; cand_count[i] = the number of j with
    sim[i, j] >= row_lse[i] + log_floor, the first cand_j.shape[1] of them in cand_j[i] (ascending).
    (Loops over slices: numba's loops over range(a, b) of a 2-D index did not vectorise, ~8x slower.)"""
    cols, cap = sim.shape[1], cand_j.shape[1]
    body = cols - cols % _LANES
    lanes = np.empty(_LANES, np.float32)
    for i in range(r0, r1):
        row = sim[i]
        top = row_maximum(row, lanes)
        lanes[:] = np.float32(0.0)
        for j0 in range(0, body, _LANES):
            chunk = row[j0:j0 + _LANES]
            for k in range(_LANES):
                lanes[k] += expf(chunk[k] - top)
        total = np.float32(0.0)
        for k in range(_LANES):
            total += lanes[k]
        for j in range(body, cols):
            total += expf(row[j] - top)
        lse = np.float32(np.log(total)) + top
        row_lse[i] = lse
        bound = lse + log_floor
        n = 0
        for j in range(cols):
            if row[j] >= bound:
                if n < cap:
                    cand_j[i, n] = j
                n += 1
        cand_count[i] = n


@njit(nogil=True, fastmath=_FLAGS, cache=True, boundscheck=False)
def col_stats_cols(sim, col_max, col_sum, block_max, c0, c1):
    """Columns [c0, c1) of sim (R, S) into a running logsumexp over rows: sum_i exp(sim[i, j] - col_max[j])
    in col_sum, with col_max raised to the block's maximum first (col_sum rescaled)."""
    top, total, block = col_max[c0:c1], col_sum[c0:c1], block_max[c0:c1]
    block[:] = sim[0, c0:c1]
    for i in range(1, sim.shape[0]):
        row = sim[i, c0:c1]
        for j in range(len(row)):
            block[j] = max(block[j], row[j])
    for j in range(len(block)):
        new_top = max(top[j], block[j])
        total[j] = total[j] * expf(top[j] - new_top)
        top[j] = new_top
    for i in range(sim.shape[0]):
        row = sim[i, c0:c1]
        for j in range(len(row)):
            total[j] += expf(row[j] - top[j])


def block_stats(sim: np.ndarray, log_floor: float, row_lse: np.ndarray, cand_j: np.ndarray,
                cand_count: np.ndarray, col_max: np.ndarray, col_sum: np.ndarray, block_max: np.ndarray,
                threads: int) -> None:
    """Both kernels over one block, each split over ``threads`` (rows, then columns)."""
    run_split(row_stats_rows, sim.shape[0], threads, sim, np.float32(log_floor), row_lse, cand_j, cand_count)
    run_split(col_stats_cols, sim.shape[1], threads, sim, col_max, col_sum, block_max)


@njit(nogil=True, fastmath=_FLAGS, cache=True, boundscheck=False)
def row_max_rows(sim, row_top, row_arg, r0, r1):
    """Rows [r0, r1) of sim (R, S), float32 or bf16 bits: row_top[i] = max_j, row_arg[i] = its first j."""
    cols = sim.shape[1]
    lanes = np.empty(_LANES, np.float32)
    for i in range(r0, r1):
        row = sim[i]
        top = row_maximum(row, lanes)
        j = 0
        while j < cols - 1 and load_f32(row[j]) != top:  # bounded: a NaN maximum equals nothing
            j += 1
        row_top[i] = top
        row_arg[i] = j


@njit(nogil=True, fastmath=_FLAGS, cache=True, boundscheck=False)
def col_max_cols(sim, col_max, c0, c1):
    """Columns [c0, c1) of sim (R, S), float32 or bf16 bits, into the running maxima col_max (float32)."""
    top = col_max[c0:c1]
    for i in range(sim.shape[0]):
        row = sim[i, c0:c1]
        for j in range(len(row)):
            top[j] = max(top[j], load_f32(row[j]))


def block_maxima(sim: np.ndarray, row_top: np.ndarray, row_arg: np.ndarray, col_max: np.ndarray,
                 threads: int) -> None:
    """Opt: the first row maxima of one block and the running column maxima, each split over ``threads``."""
    run_split(row_max_rows, sim.shape[0], threads, sim, row_top, row_arg)
    run_split(col_max_cols, sim.shape[1], threads, sim, col_max)

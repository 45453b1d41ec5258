"""numba CPU kernels of full-mode coarse matching (inference only): the log-normalisers of a block of logits
and its row-probability candidates in one pass per row, and the running column log-sum-exp. Imported
lazily by ``coarse.py``, which falls back to the PyTorch path when numba is missing or a kernel fails."""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import run_split
from ._scan_numba import expf

# sums and maxima may be reordered (vectorised): the logits are finite (NaNs are zeroed before)
_REDUCE = {"contract", "reassoc", "nsz", "nnan", "ninf"}


@njit(nogil=True, fastmath=_REDUCE, cache=True, boundscheck=False)
def row_candidates_rows(sim, log_floor, row_lse, cand_j, cand_n, r0, r1):
    """Rows [r0, r1) of a (R, S) float32 block: row_lse[i] = logsumexp_j sim[i, j], and the columns j with
    sim[i, j] >= row_lse[i] + log_floor (in increasing order) in cand_j[i, :cand_n[i]]; cand_n[i] counts them
    all, so cand_n[i] > cand_j.shape[1] means the buffer was too small."""
    cols = sim.shape[1]
    room = cand_j.shape[1]
    for i in range(r0, r1):
        top = sim[i, 0]
        for j in range(cols):
            top = max(top, sim[i, j])
        total = np.float32(0.0)
        for j in range(cols):
            total += expf(sim[i, j] - top)
        lse = np.float32(np.log(total)) + top
        row_lse[i] = lse
        cut = lse + log_floor
        n = 0
        for j in range(cols):
            if sim[i, j] >= cut:
                if n < room:
                    cand_j[i, n] = j
                n += 1
        cand_n[i] = n


@njit(nogil=True, fastmath=_REDUCE, cache=True, boundscheck=False)
def column_logsumexp_cols(sim, col_max, col_sum, c0, c1):
    """Columns [c0, c1): fold the block's rows into the running (col_max, col_sum = sum exp(x - col_max)).
    Works on local copies of the column slice (fresh arrays: the loops over a row vectorise)."""
    rows, n = sim.shape[0], c1 - c0
    top = col_max[c0:c1].copy()
    for i in range(rows):
        row = sim[i, c0:c1]
        for k in range(n):
            top[k] = max(top[k], row[k])
    acc = np.empty(n, np.float32)
    for k in range(n):
        acc[k] = col_sum[c0 + k] * expf(col_max[c0 + k] - top[k])
    for i in range(rows):
        row = sim[i, c0:c1]
        for k in range(n):
            acc[k] += expf(row[k] - top[k])
    col_max[c0:c1] = top
    col_sum[c0:c1] = acc


def row_candidates(sim: np.ndarray, log_floor: float, row_lse: np.ndarray, cand_j: np.ndarray,
                   cand_n: np.ndarray, threads: int) -> None:
    run_split(row_candidates_rows, sim.shape[0], threads, sim, np.float32(log_floor), row_lse, cand_j, cand_n)


def column_logsumexp(sim: np.ndarray, col_max: np.ndarray, col_sum: np.ndarray, threads: int) -> None:
    run_split(column_logsumexp_cols, sim.shape[1], threads, sim, col_max, col_sum)

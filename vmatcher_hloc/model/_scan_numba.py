"""Numba CPU kernels of the selective scan: inference, and training (a forward that keeps the states and
the backward). Imported lazily by ``scan.py``.

Importing this module requires numba; ``scan.py`` treats an ImportError (or a compile failure at the first
call) as "numba unavailable" and falls back to the PyTorch path.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_util import i32_as_f32, run_split


_F0 = np.float32(0.0)
_LO = np.float32(-87.33654)  # below: exp(x) < FLT_MIN, flushed to 0 (the decay is complete)
_HI = np.float32(88.0)  # above: clamped (only reached with A > 0, which VMatcher never has)
MIN_DECAY_EXPONENT = np.float32(-40.0)  # as scan.MIN_DECAY_EXPONENT: avoids denormal products


# fastmath "contract" only lets LLVM fuse a * b + c into FMAs (no reassociation, so results stay
# deterministic); faster kernels, and a slightly more accurate exp reduction.
_FLAGS = {"contract"}
LANES = 16  # channels per vector block in ``scan_lanes`` (two AVX2 / one AVX-512 register of float32)


@njit(inline="always", fastmath=_FLAGS, cache=True)
def expf(x):
    """float32 exp (Cephes expf, ~1 ulp) written branch-free so that LLVM vectorises the loop around it.

    numba has no vector exp without Intel SVML, and a scalar libm call per (b, d, t, s) would dominate the
    kernel. exp(x) = 2**k * p(r) with k = round(x / ln2), r = x - k ln2 (two-constant Cody-Waite reduction).
    Every step stays in float32 (``np.floor``, not ``math.floor``, which returns an integer and drags the
    polynomial into float64 at half the vector width).
    """
    xc = min(max(x, _LO), _HI)
    k = np.floor(xc * np.float32(1.44269504088896341) + np.float32(0.5))
    r = xc - k * np.float32(0.693359375)
    r = r - k * np.float32(-2.12194440e-4)
    p = np.float32(1.9875691500e-4)
    p = p * r + np.float32(1.3981999507e-3)
    p = p * r + np.float32(8.3334519073e-3)
    p = p * r + np.float32(4.1665795894e-2)
    p = p * r + np.float32(1.6666665459e-1)
    p = p * r + np.float32(5.0000001201e-1)
    p = p * (r * r) + r + np.float32(1.0)
    y = p * i32_as_f32((np.int32(k) + np.int32(127)) << np.int32(23))
    return y if x >= _LO else _F0


@njit(nogil=True, fastmath=_FLAGS, cache=True, boundscheck=False)
def scan_rows(u, dt, A, Bt, Ct, D, out, r0, r1):
    """out[b, d, t] = sum_s Ct[b, t, s] h_t[s] + D[d] u[b, d, t], h_t = exp(dt A) h_{t-1} + dt Bt u
    (dt A clamped at MIN_DECAY_EXPONENT), for the rows b * d_total + d in [r0, r1).

    u, dt, out: (b, d, l) float32 C-contiguous (dt already softplus'd, bias included); A: (d, n);
    Bt, Ct: (b, l, n) (time-major so that the per-step state loop reads contiguous memory); D: (d,).
    One (b, d) row at a time, its n states in a local array; everything float32.
    """
    nd, nl = u.shape[1], u.shape[2]
    ns = A.shape[1]
    h = np.empty(ns, np.float32)
    tmp = np.empty(ns, np.float32)
    for i in range(r0, r1):
        b = i // nd
        d = i - b * nd
        a = A[d]
        dd = D[d]
        h[:] = _F0
        for t in range(nl):
            dtt = dt[b, d, t]
            x = u[b, d, t]
            dtx = dtt * x
            bt = Bt[b, t]
            ct = Ct[b, t]
            for s in range(ns):  # vectorised over the states
                hs = expf(max(dtt * a[s], MIN_DECAY_EXPONENT)) * h[s] + dtx * bt[s]
                h[s] = hs
                tmp[s] = ct[s] * hs
            y = _F0
            for s in range(ns):
                y += tmp[s]
            out[b, d, t] = y + dd * x


@njit(nogil=True, fastmath=_FLAGS, cache=True, boundscheck=False)
def scan_lanes(u, dt, A, Bt, Ct, D, out, hs, r0, r1):
    """``scan_rows`` on time-major data, vectorised over channels instead of states: each work item is a
    block of ``LANES`` channels of one batch element (item i -> b = i // (d / LANES)), for items [r0, r1).

    u, dt, out: (b, l, d) float32 C-contiguous with d a multiple of LANES; A: (d, n); Bt, Ct: (b, l, n);
    D: (d,). Per step the n states of LANES channels are LANES-wide vector FMAs with no horizontal sum
    (the state-vectorised kernel reduces 16 products to one output per step), hence faster than
    ``scan_rows``.
    hs: (b, l, n, d) float32 receives every state (hs[b, t, s, c] = h_t[c, s]) for the training backward;
    pass a (b, 0, n, d) array to keep none.
    """
    keep = hs.shape[1] > 0
    nl, nd = u.shape[1], u.shape[2]
    ns = A.shape[1]
    blocks = nd // LANES
    h = np.empty((ns, LANES), np.float32)
    a = np.empty((ns, LANES), np.float32)
    y = np.empty(LANES, np.float32)
    dtx = np.empty(LANES, np.float32)
    for i in range(r0, r1):
        b = i // blocks
        d0 = (i - b * blocks) * LANES
        for s in range(ns):
            for k in range(LANES):
                a[s, k] = A[d0 + k, s]
                h[s, k] = _F0
        for t in range(nl):
            dtt = dt[b, t, d0:d0 + LANES]
            x = u[b, t, d0:d0 + LANES]
            for k in range(LANES):
                y[k] = _F0
                dtx[k] = dtt[k] * x[k]
            for s in range(ns):
                bs = Bt[b, t, s]
                cs = Ct[b, t, s]
                for k in range(LANES):
                    hk = expf(max(dtt[k] * a[s, k], MIN_DECAY_EXPONENT)) * h[s, k] + dtx[k] * bs
                    h[s, k] = hk
                    y[k] += cs * hk
                if keep:
                    for k in range(LANES):
                        hs[b, t, s, d0 + k] = h[s, k]
            for k in range(LANES):
                out[b, t, d0 + k] = y[k] + D[d0 + k] * x[k]


@njit(nogil=True, fastmath=_FLAGS, cache=True, boundscheck=False)
def scan_lanes_backward(u, dt, A, Bt, Ct, hs, gy, ddt, du, dA, dB, dC, r0, r1):
    """Gradients of y = scan_with_states(...) for batch elements [r0, r1) (one item per batch element, so
    that the sums over channels into dB / dC have a single writer), from gy = dL/dy (b, l, d).

    The adjoint g_t = dL/dh_t = C_t gy_t + a_{t+1} g_{t+1} (a_t = exp(dt_t A)) runs backwards in time:
    dL/d(dt_t A) = g_t h_{t-1} a_t; dL/d(dt_t u_t) = sum_s g_t B_t; dB_t = sum_c g_t dt_t u_t;
    dC_t = sum_c gy_t h_t. Outputs: ddt, du (b, l, d); dA (b, d, n) per batch element (summed by the
    caller); dB, dC (b, l, n). Same formulas as the chunked PyTorch backward (the clamp of dt A at
    MIN_DECAY_EXPONENT is not differentiated: there a_t = 4e-18 and the terms vanish).
    """
    nl, nd = u.shape[1], u.shape[2]
    ns = A.shape[1]
    blocks = nd // LANES
    g = np.empty((ns, LANES), np.float32)
    a = np.empty((ns, LANES), np.float32)
    a_next = np.empty((ns, LANES), np.float32)
    a_cur = np.empty((ns, LANES), np.float32)
    acc_dt = np.empty(LANES, np.float32)
    acc_x = np.empty(LANES, np.float32)
    dtx = np.empty(LANES, np.float32)
    tmp = np.empty(LANES, np.float32)
    for b in range(r0, r1):
        for t in range(nl):
            for s in range(ns):
                dB[b, t, s] = _F0
                dC[b, t, s] = _F0
        for blk in range(blocks):
            d0 = blk * LANES
            for s in range(ns):
                for k in range(LANES):
                    a[s, k] = A[d0 + k, s]
                    g[s, k] = _F0
                    a_next[s, k] = _F0
                    dA[b, d0 + k, s] = _F0
            for t in range(nl - 1, -1, -1):
                dtt = dt[b, t, d0:d0 + LANES]
                x = u[b, t, d0:d0 + LANES]
                dy = gy[b, t, d0:d0 + LANES]
                for k in range(LANES):
                    acc_dt[k] = _F0
                    acc_x[k] = _F0
                    dtx[k] = dtt[k] * x[k]
                for s in range(ns):
                    bs = Bt[b, t, s]
                    cs = Ct[b, t, s]
                    state = hs[b, t, s, d0:d0 + LANES]
                    for k in range(LANES):
                        gk = a_next[s, k] * g[s, k] + cs * dy[k]
                        g[s, k] = gk
                        ak = expf(max(dtt[k] * a[s, k], MIN_DECAY_EXPONENT))
                        a_cur[s, k] = ak
                        acc_x[k] += gk * bs
                        tmp[k] = dy[k] * state[k]
                    total = _F0
                    for k in range(LANES):
                        total += tmp[k]
                    dC[b, t, s] += total
                    for k in range(LANES):
                        tmp[k] = g[s, k] * dtx[k]
                    total = _F0
                    for k in range(LANES):
                        total += tmp[k]
                    dB[b, t, s] += total
                    if t > 0:
                        prev = hs[b, t - 1, s, d0:d0 + LANES]
                        for k in range(LANES):
                            z = g[s, k] * prev[k] * a_cur[s, k]
                            acc_dt[k] += z * a[s, k]
                            dA[b, d0 + k, s] += z * dtt[k]
                for s in range(ns):
                    for k in range(LANES):
                        a_next[s, k] = a_cur[s, k]
                for k in range(LANES):
                    ddt[b, t, d0 + k] = acc_dt[k] + acc_x[k] * x[k]
                    du[b, t, d0 + k] = acc_x[k] * dtt[k]


def scan_with_states(u, dt, A, Bt, Ct, out, hs, threads: int) -> None:
    """Training forward: ``scan_lanes`` without the D term, keeping every state in hs (b, l, n, d)."""
    zeros = np.zeros(u.shape[2], np.float32)
    run_split(scan_lanes, u.shape[0] * (u.shape[2] // LANES), threads, u, dt, A, Bt, Ct, zeros, out, hs)


def scan_backward(u, dt, A, Bt, Ct, hs, gy, ddt, du, dA, dB, dC, threads: int) -> None:
    """``scan_lanes_backward`` over the batch elements."""
    run_split(scan_lanes_backward, u.shape[0], threads, u, dt, A, Bt, Ct, hs, gy, ddt, du, dA, dB, dC)


def scan(u, dt, A, Bt, Ct, D, out, threads: int, time_major: bool = False) -> None:
    """Run a kernel over all work items, split over ``threads`` threads.

    ``time_major=False``: u, dt, out are (b, d, l) and ``scan_rows`` runs per (b, d) row;
    ``time_major=True``: they are (b, l, d) with d % LANES == 0 and ``scan_lanes`` runs per channel block.
    """
    if time_major:
        no_states = np.empty((u.shape[0], 0, A.shape[1], u.shape[2]), np.float32)
        run_split(scan_lanes, u.shape[0] * (u.shape[2] // LANES), threads, u, dt, A, Bt, Ct, D, out, no_states)
    else:
        run_split(scan_rows, u.shape[0] * u.shape[1], threads, u, dt, A, Bt, Ct, D, out)

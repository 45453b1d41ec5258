"""Selective scans for training on CPU (spec §10.4): a Numba kernel with a hand-written backward pass
(``fast_selective_scan``, the default for training) and a chunked closed form in plain PyTorch
(``chunked_selective_scan``, autograd, used when Numba is missing or on other devices).

Within a chunk, with S_t = cumsum(delta * A): h_t = exp(S_t) * (h_0 + sum_{s<=t} exp(-S_s) delta_s B_s u_s),
so the whole chunk is a few vectorised cumsums instead of a Python loop over tokens; chunk states are then
chained. The chunk length is picked per call so that sum(delta * max|A|) within a chunk stays <= ``max_log``
(exp(-S) finite in fp32). Same signature and semantics as the model's ``selective_scan``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


@torch.no_grad()
def _chunk_length(delta: torch.Tensor, a_max: torch.Tensor, max_log: float) -> int:
    rate = (delta * a_max[None, :, None]).amax(dim=(0, 1))  # (L,) upper bound over batch and channels
    length = rate.shape[0]
    chunk = 1 << max(0, (length - 1).bit_length())
    while chunk > 1:
        pad = (-length) % chunk
        sums = F.pad(rate, (0, pad)).reshape(-1, chunk).sum(1)
        if float(sums.max()) <= max_log:
            break
        chunk //= 2
    return chunk


def chunked_selective_scan(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                           C: torch.Tensor, D: torch.Tensor | None = None, z: torch.Tensor | None = None,
                           delta_bias: torch.Tensor | None = None, delta_softplus: bool = False,
                           max_log: float = 60.0) -> torch.Tensor:
    """u, delta (b, d, l); A (d, n); B, C (b, n, l); D (d,) -> y (b, d, l) in the dtype of u (fp32 math)."""
    dtype = u.dtype
    u, delta, A, B, C = u.float(), delta.float(), A.float(), B.float(), C.float()
    if delta_bias is not None:
        delta = delta + delta_bias.float()[None, :, None]
    if delta_softplus:
        delta = F.softplus(delta)
    b, d, length = u.shape
    n = A.shape[1]
    chunk = _chunk_length(delta, A.abs().amax(1), max_log)
    pad = (-length) % chunk
    if pad:  # padded steps have delta = 0: no decay and no input
        u, delta = F.pad(u, (0, pad)), F.pad(delta, (0, pad))
        B, C = F.pad(B, (0, pad)), F.pad(C, (0, pad))
    nc = (length + pad) // chunk
    dA = (delta[..., None] * A[None, :, None, :]).reshape(b, d, nc, chunk, n)
    S = dA.cumsum(3)
    x = ((delta * u)[..., None] * B.transpose(1, 2)[:, None]).reshape(b, d, nc, chunk, n)
    eS = S.exp()
    h = x if chunk == 1 else eS * (torch.exp(-S) * x).cumsum(3)  # chunk-local states
    if nc > 1:
        decay, local_end = eS[:, :, :, -1].unbind(2), h[:, :, :, -1].unbind(2)
        carries = [torch.zeros_like(local_end[0])]
        for k in range(nc - 1):
            carries.append(local_end[k] + decay[k] * carries[-1])
        h = h + eS * torch.stack(carries, dim=2)[:, :, :, None]
    h = h.reshape(b, d, nc * chunk, n)
    y = (h * C.transpose(1, 2)[:, None]).sum(-1)
    if D is not None:
        y = y + D.float()[None, :, None] * u
    y = y[..., :length]
    if z is not None:
        y = y * F.silu(z.float())
    return y.to(dtype)


def reference_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False) -> torch.Tensor:
    """Sequential loop over tokens: the plain definition, for tests."""
    dtype = u.dtype
    u, delta, A, B, C = u.float(), delta.float(), A.float(), B.float(), C.float()
    if delta_bias is not None:
        delta = delta + delta_bias.float()[None, :, None]
    if delta_softplus:
        delta = F.softplus(delta)
    b, d, length = u.shape
    h = u.new_zeros(b, d, A.shape[1])
    ys = []
    for t in range(length):
        h = torch.exp(delta[:, :, t, None] * A) * h + delta[:, :, t, None] * B[:, None, :, t] * u[:, :, t, None]
        ys.append((h * C[:, None, :, t]).sum(-1))
    y = torch.stack(ys, -1)
    if D is not None:
        y = y + D.float()[None, :, None] * u
    if z is not None:
        y = y * F.silu(z.float())
    return y.to(dtype)


# ---------------------------------------------------------------------------------------------------
# Numba kernel: sequential over tokens, parallel over (batch, channel); states kept for the backward pass.

try:
    import numba
    import numpy as np
    from numba import njit, prange
except ImportError:  # pragma: no cover - numba is a declared dependency
    numba = None

if numba is not None:
    @njit(parallel=True, cache=True, fastmath=False)
    def _scan_fwd(u, delta, A, Bt, Ct, hs, y):  # pragma: no cover - compiled
        nb, nd, length = u.shape
        n = A.shape[1]
        for idx in prange(nb * nd):
            b, d = idx // nd, idx % nd
            h = np.zeros(n, np.float32)
            for t in range(length):
                dt = delta[b, d, t]
                x = dt * u[b, d, t]
                acc = np.float32(0.0)
                for k in range(n):
                    h[k] = np.exp(dt * A[d, k]) * h[k] + x * Bt[b, t, k]
                    acc += h[k] * Ct[b, t, k]
                    hs[b, d, t, k] = h[k]
                y[b, d, t] = acc

    @njit(parallel=True, cache=True, fastmath=False)
    def _scan_bwd(u, delta, A, Bt, Ct, hs, dy, du, ddelta, dA_part, dB_part, dC_part):  # pragma: no cover
        nb, nd, length = u.shape
        n = A.shape[1]
        for idx in prange(nb * nd):
            b, d = idx // nd, idx % nd
            g = np.zeros(n, np.float32)
            for t in range(length - 1, -1, -1):
                dt = delta[b, d, t]
                ut = u[b, d, t]
                dyt = dy[b, d, t]
                du_acc = np.float32(0.0)
                ddt_acc = np.float32(0.0)
                for k in range(n):
                    gk = g[k] + dyt * Ct[b, t, k]
                    dC_part[b, d, t, k] = dyt * hs[b, d, t, k]
                    hprev = hs[b, d, t - 1, k] if t > 0 else np.float32(0.0)
                    a = np.exp(dt * A[d, k])
                    bk = Bt[b, t, k]
                    dB_part[b, d, t, k] = gk * dt * ut
                    du_acc += gk * dt * bk
                    ddt_acc += gk * (ut * bk + hprev * a * A[d, k])
                    dA_part[b, d, k] += gk * hprev * a * dt
                    g[k] = gk * a
                du[b, d, t] = du_acc
                ddelta[b, d, t] = ddt_acc


class _NumbaScan(torch.autograd.Function):
    """y_t = sum_n C_t h_t, h_t = exp(delta_t A) h_{t-1} + delta_t B_t u_t (no D, no bias, no softplus)."""

    @staticmethod
    def forward(ctx, u, delta, A, B, C):
        u_, dl_ = u.detach().float().contiguous().numpy(), delta.detach().float().contiguous().numpy()
        A_ = A.detach().float().contiguous().numpy()
        Bt = B.detach().float().transpose(1, 2).contiguous().numpy()
        Ct = C.detach().float().transpose(1, 2).contiguous().numpy()
        nb, nd, length = u_.shape
        hs = np.empty((nb, nd, length, A_.shape[1]), np.float32)
        y = np.empty((nb, nd, length), np.float32)
        _scan_fwd(u_, dl_, A_, Bt, Ct, hs, y)
        ctx.saved = (u_, dl_, A_, Bt, Ct, hs)
        return torch.from_numpy(y)

    @staticmethod
    def backward(ctx, dy):
        u_, dl_, A_, Bt, Ct, hs = ctx.saved
        nb, nd, length = u_.shape
        n = A_.shape[1]
        du = np.empty_like(u_)
        ddelta = np.empty_like(u_)
        dA_part = np.zeros((nb, nd, n), np.float32)
        dB_part = np.empty((nb, nd, length, n), np.float32)
        dC_part = np.empty((nb, nd, length, n), np.float32)
        _scan_bwd(u_, dl_, A_, Bt, Ct, hs, dy.float().contiguous().numpy(), du, ddelta, dA_part, dB_part, dC_part)
        ctx.saved = None
        dB = torch.from_numpy(dB_part).sum(1).transpose(1, 2)
        dC = torch.from_numpy(dC_part).sum(1).transpose(1, 2)
        return (torch.from_numpy(du), torch.from_numpy(ddelta), torch.from_numpy(dA_part).sum(0), dB, dC)


def fast_selective_scan(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                        C: torch.Tensor, D: torch.Tensor | None = None, z: torch.Tensor | None = None,
                        delta_bias: torch.Tensor | None = None, delta_softplus: bool = False) -> torch.Tensor:
    """Selective scan with the Numba kernel on CPU (fp32 math; output in the dtype of u); other devices
    or no Numba: ``chunked_selective_scan``."""
    if numba is None or u.device.type != "cpu":
        return chunked_selective_scan(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    dtype = u.dtype
    uf, delta = u.float(), delta.float()
    if delta_bias is not None:
        delta = delta + delta_bias.float()[None, :, None]
    if delta_softplus:
        delta = F.softplus(delta)
    y = _NumbaScan.apply(uf, delta, A.float(), B.float(), C.float())
    if D is not None:
        y = y + D.float()[None, :, None] * uf
    if z is not None:
        y = y * F.silu(z.float())
    return y.to(dtype)

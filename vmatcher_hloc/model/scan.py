"""Selective scan of the Mamba mixer, with interchangeable implementations.

    Δ = softplus(delta + delta_bias);  h_t = exp(Δ_t A) h_{t-1} + Δ_t B_t u_t,  h_{-1} = 0;
    y_t = Σ_s C_t[s] h_t[:, s] + D u_t.

All math runs in fp32 (fp64 when ``u`` is fp64, for gradcheck); y is returned in ``u.dtype``.

Implementations (``impl``):
- ``"cuda"``: mamba_ssm's CUDA kernel (``selective_scan_fn``, backend "scan_cuda") for CUDA tensors.
- ``"numba"``: compiled CPU loop kernels (backend "scan"), split over ``torch.get_num_threads()`` threads;
  with autograd (fp32, channels a multiple of 16) a forward that keeps the states and a hand-written
  backward kernel.
- ``"chunked"``: pure PyTorch, differentiable (hand-written backward), stable for any decay. The sequence is
  cut into ~sqrt(l) chunks; the recurrence runs step by step inside all chunks at once (vectorised over
  chunks), and chunk-end states are chained. Only decay factors exp(Δ A) <= 1 (A <= 0) and their products
  are formed, so nothing can overflow, unlike the cumsum closed form exp(S_t) Σ exp(-S_s) x_s, whose exp(-S)
  overflows on large decays unless the chunks shrink; precision is that of the sequential loop.
- ``"ref"``: the plain sequential loop (mamba's ``selective_scan_ref`` semantics), for tests.
- ``"auto"``: cuda, else numba, where their backend applies (:mod:`.kernels`); else chunked.

The backends follow the switch of :mod:`.kernels`: with ``kernels.mode() == "torch"``, ``"auto"`` is the
chunked scan and asking for ``"cuda"`` or ``"numba"`` is an error.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from . import kernels
from .common import needs_grad

Tensor = torch.Tensor
IMPLS = ("auto", "cuda", "numba", "chunked", "ref")


def _mamba_fn() -> Callable | None:
    """mamba_ssm's ``selective_scan_fn`` or None."""
    return getattr(kernels.module("scan_cuda"), "selective_scan_fn", None)


def _is_cuda(t: Tensor) -> bool:
    return t.is_cuda


def _check_shapes(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor | None,
                  delta_bias: Tensor | None) -> None:
    if u.dim() != 3:
        raise ValueError(f"selective_scan: u must be (batch, d, l), got shape {tuple(u.shape)}")
    b, d, l = u.shape
    n = A.shape[-1] if A.dim() == 2 else -1
    expected = {"delta": (delta, (b, d, l)), "A": (A, (d, n)), "B": (B, (b, n, l)), "C": (C, (b, n, l))}
    if D is not None:
        expected["D"] = (D, (d,))
    if delta_bias is not None:
        expected["delta_bias"] = (delta_bias, (d,))
    for name, (t, shape) in expected.items():
        if tuple(t.shape) != shape:
            raise ValueError(f"selective_scan: {name} must have shape {shape} for u {tuple(u.shape)} "
                             f"and A {tuple(A.shape)}, got {tuple(t.shape)}")


def _compute_dtype(u: Tensor) -> torch.dtype:
    return torch.float64 if u.dtype == torch.float64 else torch.float32


def _delta(delta: Tensor, delta_bias: Tensor | None, delta_softplus: bool, dtype: torch.dtype,
           channel_dim: int = -2) -> Tensor:
    dt = delta.to(dtype)
    if delta_bias is not None:
        dt = dt + (delta_bias.to(dtype)[:, None] if channel_dim == -2 else delta_bias.to(dtype))
    return F.softplus(dt) if delta_softplus else dt  # threshold 20, as mamba's kernel


def selective_scan(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor | None,
                   delta_bias: Tensor | None = None, delta_softplus: bool = True,
                   impl: str = "auto") -> Tensor:
    """Selective scan with variable B/C (shared across channels).

    Shapes: u, delta (b, d, l); A (d, n); B, C (b, n, l); D, delta_bias (d,). Inputs may be any float dtype
    and non-contiguous; accumulation is fp32; returns (b, d, l) in u.dtype. ``impl``: see the module doc.
    """
    if impl not in IMPLS:
        raise ValueError(f"selective_scan: unknown impl {impl!r}, expected one of {IMPLS}")
    _check_shapes(u, delta, A, B, C, D, delta_bias)
    if impl in ("cuda", "numba") and kernels.mode() == "torch":
        raise ValueError(f"selective_scan: impl={impl!r} while the kernels switch is 'torch' (PyTorch only)")
    args = (u, delta, A, B, C, D, delta_bias, delta_softplus)
    grad = needs_grad(u, delta, A, B, C, D, delta_bias)
    cuda = _is_cuda(u)
    if impl == "auto":
        if cuda:
            impl = "cuda" if _mamba_fn() is not None else "chunked"
        elif (not grad or _numba_grad_applies(u)) and kernels.applies("scan", u, delta, A, B, C) is not None:
            impl = "numba"
        else:
            impl = "chunked"
    if impl == "cuda":
        if not cuda:
            raise ValueError("selective_scan: impl='cuda' needs CUDA tensors")
        fn = _mamba_fn()
        if fn is not None:
            return _scan_cuda(fn, *args)
        impl = "chunked"  # not importable: warned once by kernels.module
    if impl == "numba":
        if cuda or (grad and not _numba_grad_applies(u)):
            raise ValueError("selective_scan: impl='numba' runs on CPU, with autograd only for fp32/bf16 inputs "
                             "with d a multiple of 16; use 'chunked' (or 'auto') otherwise")
        out = _scan_numba_grad(*args) if grad else _scan_numba(*args)
        if out is not None:
            return out
        impl = "chunked"
    if impl == "ref":
        return selective_scan_ref(*args)
    return selective_scan_chunked(*args)


def selective_scan_ref(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor | None,
                       delta_bias: Tensor | None = None, delta_softplus: bool = True) -> Tensor:
    """Plain sequential loop over l (mamba's ``selective_scan_ref`` semantics): the test reference."""
    dtype = _compute_dtype(u)
    dt = _delta(delta, delta_bias, delta_softplus, dtype)
    uf, Bf, Cf = u.to(dtype), B.to(dtype), C.to(dtype)
    dA = torch.exp(dt[..., None] * A.to(dtype)[None, :, None, :])  # (b, d, l, n)
    dBu = (dt * uf)[..., None] * Bf.transpose(1, 2)[:, None]  # (b, d, l, n)
    h = uf.new_zeros(u.shape[0], u.shape[1], A.shape[1])
    ys = []
    # unbind, not indexing: one backward node per tensor instead of a zero-filled full gradient per step
    for dA_t, dBu_t, C_t in zip(dA.unbind(2), dBu.unbind(2), Cf.unbind(2)):
        h = dA_t * h + dBu_t
        ys.append(torch.einsum("bdn,bn->bd", h, C_t))
    y = torch.stack(ys, -1) if ys else uf.clone()
    if D is not None:
        y = y + uf * D.to(dtype)[:, None]
    return y.to(u.dtype)


# ----------------------------------------------------------------------------------------------------------
# CUDA (mamba_ssm)


def _scan_cuda(fn: Callable, u, delta, A, B, C, D, delta_bias, delta_softplus) -> Tensor:
    # The kernel wants delta / variable B, C in u's dtype and fp32 A, D, delta_bias, and (B, D, L) memory
    # (the Mamba mixer passes transposed views of time-major tensors).
    u = u.contiguous()
    return fn(u, delta.to(u.dtype).contiguous(), A.float(), B.to(u.dtype).contiguous(), C.to(u.dtype).contiguous(),
              D=None if D is None else D.float(), z=None,
              delta_bias=None if delta_bias is None else delta_bias.float(),
              delta_softplus=delta_softplus, return_last_state=False)


# ----------------------------------------------------------------------------------------------------------
# numba (CPU)


def _time_major_inputs(u, delta, A, B, C, delta_bias, delta_softplus) -> tuple[Tensor, ...]:
    """float32 (dt after softplus, u) as (b, l, d), A (d, n), B, C as (b, l, n), contiguous, for the lanes
    kernels (the Mamba mixer passes transposed views of time-major tensors: no copies then)."""
    f32 = torch.float32
    dt = _delta(delta.transpose(1, 2), delta_bias, delta_softplus, f32, channel_dim=-1).contiguous()
    return (dt, u.transpose(1, 2).to(f32).contiguous(), A.to(f32).contiguous(),
            B.to(f32).transpose(1, 2).contiguous(), C.to(f32).transpose(1, 2).contiguous())


def _scan_numba(u, delta, A, B, C, D, delta_bias, delta_softplus) -> Tensor | None:
    """numba kernel; None when numba is unavailable or fails (warned once, then never retried)."""
    mod = kernels.module("scan")
    if mod is None:
        return None
    with torch.no_grad():
        b, d, l = u.shape
        f32 = torch.float32
        # channel blocks of LANES need time-major (b, l, d) inputs; any other d takes the per-row kernel
        time_major = d % mod.LANES == 0
        if time_major:
            dt, uf, Af, Bt, Ct = _time_major_inputs(u, delta, A, B, C, delta_bias, delta_softplus)
        else:
            dt = _delta(delta, delta_bias, delta_softplus, f32).contiguous()  # vectorised softplus in torch
            uf = u.to(f32).contiguous()
            Bt = B.to(f32).transpose(1, 2).contiguous()  # (b, l, n): contiguous per time step
            Ct = C.to(f32).transpose(1, 2).contiguous()
            Af = A.to(f32).contiguous()
        Df = D.to(f32).contiguous() if D is not None else uf.new_zeros(d)
        out = torch.empty(uf.shape, dtype=f32)
        if not kernels.run("scan", "scan", uf.numpy(), dt.numpy(), Af.numpy(), Bt.numpy(), Ct.numpy(), Df.numpy(),
                          out.numpy(), threads=torch.get_num_threads(), time_major=time_major):
            return None
        if time_major:
            out = out.transpose(1, 2)  # (b, d, l) view; the caller concatenates it (a copy) anyway
    return out.to(u.dtype)


def _numba_grad_applies(u: Tensor) -> bool:
    """The training kernels are float32 and vectorised over blocks of 16 channels."""
    return u.dtype != torch.float64 and u.shape[1] % 16 == 0 and not u.is_cuda


class _KernelFailed(RuntimeError):
    pass


def _arrays(*tensors: Tensor) -> list:
    return [t.detach().numpy() for t in tensors]


class _NumbaScan(torch.autograd.Function):
    """y = Σ_s C_t h_t on time-major float32 tensors dt, u (b, l, d), A (d, n), Bt, Ct (b, l, n), by the numba
    kernels: the forward keeps the states (b, l, n, d) for the backward kernel."""

    @staticmethod
    def forward(ctx, dt: Tensor, u: Tensor, A: Tensor, Bt: Tensor, Ct: Tensor) -> Tensor:
        b, l, d = u.shape
        out, hs = torch.empty(b, l, d), torch.empty(b, l, A.shape[1], d)
        mod = kernels.module("scan")
        if not kernels.run("scan", "scan_with_states", *_arrays(u, dt, A, Bt, Ct, out, hs),
                           torch.get_num_threads()):
            raise _KernelFailed
        ctx.kernels = mod  # the module that ran the forward runs the backward
        ctx.save_for_backward(dt, u, A, Bt, Ct, hs)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, gy: Tensor):
        dt, u, A, Bt, Ct, hs = ctx.saved_tensors
        gy = gy.float().contiguous()
        ddt, du, dB, dC = (torch.empty_like(t) for t in (dt, u, Bt, Ct))
        dA = torch.empty(u.shape[0], *A.shape)
        # the forward kernel compiled and ran, so a failure here is a bug to surface, not to fall back from
        ctx.kernels.scan_backward(*_arrays(u, dt, A, Bt, Ct, hs, gy, ddt, du, dA, dB, dC), torch.get_num_threads())
        return ddt, du, dA.sum(0), dB, dC


def _scan_numba_grad(u, delta, A, B, C, D, delta_bias, delta_softplus) -> Tensor:
    """Differentiable numba scan (CPU training): softplus, D and the layout changes are autograd ops, the
    recurrence and its backward are the kernels. The chunked scan where numba is unavailable or fails."""
    if kernels.module("scan") is not None:
        with torch.autocast(u.device.type, enabled=False):
            dt, uf, Af, Bt, Ct = _time_major_inputs(u, delta, A, B, C, delta_bias, delta_softplus)
            try:
                y = _NumbaScan.apply(dt, uf, Af, Bt, Ct).transpose(1, 2)
            except _KernelFailed:  # warned once by kernels.run; the backend stays disabled
                y = None
            if y is not None:
                if D is not None:
                    y = y + uf.transpose(1, 2) * D.float()[:, None]
                return y.to(u.dtype)
    return selective_scan_chunked(u, delta, A, B, C, D, delta_bias, delta_softplus)


# ----------------------------------------------------------------------------------------------------------
# chunked PyTorch (differentiable)


def _chunk_len(l: int) -> int:
    # T steps inside the chunks plus l/T chunk-chaining steps: Python overhead is smallest at T ~ sqrt(l).
    return max(1, math.ceil(math.sqrt(l)))


def _to_chunks(x: Tensor, T: int, nc: int) -> Tensor:
    """(b, k, l) -> zero-padded (T, b, nc, k) contiguous: step t of every chunk is one contiguous slab."""
    x = F.pad(x, (0, nc * T - x.shape[-1]))
    return x.view(x.shape[0], x.shape[1], nc, T).permute(3, 0, 2, 1).contiguous()


# Decay exponents Δ·A are clamped at this value before exp (in the chunked and numba paths). A factor
# exp(-40) = 4e-18 instead of a smaller one changes h by < 4e-18 |h_{t-1}|, far below fp32 resolution, and it
# keeps the scan fast: torch.exp on inputs below -87 (denormal/zero results) and products with denormals
# are far slower, which otherwise makes large decays (trained or random weights) crawl.
MIN_DECAY_EXPONENT = -40.0


def _decay(dt: Tensor, A: Tensor) -> Tensor:
    """exp(max(dt ⊗ A, MIN_DECAY_EXPONENT)) for dt (..., d) and A (d, n) -> (..., d, n)."""
    e = dt.unsqueeze(-1) * A
    return e.clamp_(min=MIN_DECAY_EXPONENT).exp_()


class _ChunkedScan(torch.autograd.Function):
    """y_t = Σ_n C_t h_t on chunk-laid-out inputs: dt, u (T, b, nc, d); A (d, n); B, C (T, b, nc, n).

    Step t of all nc chunks is one (b, nc, d, n) slab that stays in cache; the (T, b, nc, d, n) decay and
    input tensors are never materialised (fresh tensors that large cost more in page faults than the math).
    Forward: (1) run every chunk from a zero state to get its end state, (2) chain the chunk-end states
    with the chunk decays P = exp(A Σ Δ), (3) rerun every chunk from its true initial state, emitting y.
    Backward runs the same scheme backwards on the adjoint g_t = dL/dh_t = C_t dy_t + a_{t+1} g_{t+1}.
    Only the states hs (T, b, nc, d, n) are kept for the backward.
    """

    @staticmethod
    def forward(ctx, dt: Tensor, u: Tensor, A: Tensor, B: Tensor, C: Tensor) -> Tensor:
        T, b, nc, d = dt.shape
        dtu = dt * u
        Bx, Cx = B.unsqueeze(-2), C.unsqueeze(-1)

        def step(h: Tensor, t: int, out: Tensor | None = None) -> Tensor:  # h_t from h_{t-1}
            return torch.addcmul(dtu[t].unsqueeze(-1) * Bx[t], _decay(dt[t], A), h, out=out)

        H0 = dt.new_zeros(b, nc, d, A.shape[1])  # state entering each chunk
        if nc > 1:
            h = H0
            for t in range(T):
                h = step(h, t)
            P = _decay(dt.sum(0), A)
            carry = H0[:, 0]
            for c in range(1, nc):
                carry = torch.addcmul(h[:, c - 1], P[:, c - 1], carry)
                H0[:, c] = carry
        save = any(ctx.needs_input_grad)
        hs = dt.new_empty((T,) + H0.shape) if save else None
        ys = []
        h = H0
        for t in range(T):
            h = step(h, t, out=hs[t] if save else None)
            ys.append(torch.matmul(h, Cx[t]))
        ctx.save_for_backward(dt, u, A, B, C, hs, H0)
        return torch.stack(ys).squeeze(-1)

    @staticmethod
    @once_differentiable
    def backward(ctx, gy: Tensor):
        dt, u, A, B, C, hs, H0 = ctx.saved_tensors
        T, b, nc, d = dt.shape
        gy = gy.to(dt.dtype).contiguous()
        dtu = dt * u
        Cx = C.unsqueeze(-2)

        def source(t: int) -> Tensor:  # dy_t ⊗ C_t
            return gy[t].unsqueeze(-1) * Cx[t]

        R = torch.zeros_like(H0)  # adjoint flowing into the last step of each chunk from the next chunk
        if nc > 1:
            g = source(T - 1)
            for t in range(T - 2, -1, -1):
                g = torch.addcmul(source(t), _decay(dt[t + 1], A), g)
            Q = _decay(dt[1:].sum(0), A)  # decay over steps 1..T-1 of each chunk
            a0 = _decay(dt[0], A)
            start = g[:, nc - 1]
            for c in range(nc - 2, -1, -1):
                r = a0[:, c + 1] * start
                R[:, c] = r
                start = torch.addcmul(g[:, c], Q[:, c], r)
        gB = torch.empty_like(dt)  # Σ_n g B: gradient of Δ u
        gdecay = torch.empty_like(dt)  # Σ_n z A with z = dL/d(Δ A) = g_t h_{t-1} a_t
        dB = torch.empty_like(B)
        dC = torch.empty_like(C)
        zdt = torch.zeros_like(H0)  # Σ_t z Δ, summed over (b, nc) at the end
        a_next = None
        for t in range(T - 1, -1, -1):
            g = source(t).add_(R) if t == T - 1 else torch.addcmul(source(t), a_next, g)
            a_t = _decay(dt[t], A)
            z = torch.mul(g, hs[t - 1] if t > 0 else H0).mul_(a_t)
            zdt.addcmul_(z, dt[t].unsqueeze(-1))
            torch.sum(z.mul_(A), -1, out=gdecay[t])
            torch.matmul(g, B[t].unsqueeze(-1), out=gB[t].unsqueeze(-1))
            torch.matmul(dtu[t].unsqueeze(-2), g, out=dB[t].unsqueeze(-2))
            torch.matmul(gy[t].unsqueeze(-2), hs[t], out=dC[t].unsqueeze(-2))
            a_next = a_t
        ddt = torch.addcmul(gdecay, gB, u)
        du = gB * dt
        dA = zdt.sum((0, 1))
        return ddt, du, dA, dB, dC


def selective_scan_chunked(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor | None,
                           delta_bias: Tensor | None = None, delta_softplus: bool = True,
                           chunk: int | None = None) -> Tensor:
    """Differentiable PyTorch scan, finite and accurate for any decay (see the module docstring)."""
    b, d, l = u.shape
    dtype = _compute_dtype(u)
    uf = u.to(dtype)
    if l == 0:
        return u.clone()
    T = chunk or _chunk_len(l)
    nc = -(-l // T)
    dt = _delta(delta, delta_bias, delta_softplus, dtype)  # zero-padded after softplus: a = 1, x = 0 there
    with torch.autocast(u.device.type, enabled=False):  # fp32 accumulation even inside an autocast region
        y = _ChunkedScan.apply(_to_chunks(dt, T, nc), _to_chunks(uf, T, nc), A.to(dtype),
                               _to_chunks(B.to(dtype), T, nc), _to_chunks(C.to(dtype), T, nc))
    y = y.permute(1, 3, 2, 0).reshape(b, d, nc * T)[..., :l]
    if D is not None:
        y = y + uf * D.to(dtype)[:, None]
    return y.to(u.dtype)

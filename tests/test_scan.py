"""Selective scan: all implementations against the reference loop; gradients, dispatch, fallback."""

from __future__ import annotations

import importlib.util
import logging
import sys
import types

import pytest
import torch

from vmatcher_hloc.model import kernels, scan

HAS_NUMBA = importlib.util.find_spec("numba") is not None
REF = scan.selective_scan_ref  # unpatched, for fakes
IMPLS = ["chunked", pytest.param("numba", marks=pytest.mark.skipif(not HAS_NUMBA, reason="numba missing"))]


@pytest.fixture(autouse=True)
def _fresh_kernels():
    """A backend made to fail by one test is imported afresh for the next."""
    yield
    kernels.reset()


def make_inputs(b=2, d=8, n=16, l=37, delta_range=(-5.0, 2.0), a_range=(1.0, 16.0), seed=0,
                dtype=torch.float32):
    """Random scan inputs; |A| log-uniform in a_range, pre-softplus delta uniform in delta_range."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(a_range).log()
    A = -torch.exp(lo + (hi - lo) * torch.rand(d, n, generator=g))
    delta = delta_range[0] + (delta_range[1] - delta_range[0]) * torch.rand(b, d, l, generator=g)
    return dict(u=torch.randn(b, d, l, generator=g).to(dtype), delta=delta.to(dtype), A=A,
                B=torch.randn(b, n, l, generator=g).to(dtype), C=torch.randn(b, n, l, generator=g).to(dtype),
                D=torch.randn(d, generator=g), delta_bias=0.5 * torch.randn(d, generator=g))


def rel_err(y: torch.Tensor, ref: torch.Tensor) -> float:
    return ((y.double() - ref.double()).abs().max() / ref.double().abs().max().clamp_min(1e-30)).item()


CASES = {
    "mild": dict(),
    "extreme_delta": dict(delta_range=(-20.0, 20.0)),
    "huge_decay": dict(delta_range=(-20.0, 20.0), a_range=(1.0, 1e3)),
    "tiny_decay": dict(delta_range=(-20.0, 20.0), a_range=(1e-6, 1e-2)),
    "long": dict(l=300, d=4, delta_range=(-3.0, 3.0), a_range=(1e-2, 1e2)),
    "l1": dict(l=1),
    "small_n": dict(n=3, d=5, l=10),
    # d a multiple of 16: the numba path takes the channel-vectorised kernel (scan_lanes)
    "lanes": dict(d=32, l=50),
    "lanes_huge_decay": dict(d=16, delta_range=(-20.0, 20.0), a_range=(1.0, 1e3)),
    "lanes_tiny_decay": dict(d=16, l=200, delta_range=(-20.0, 20.0), a_range=(1e-6, 1e-2)),
}


def test_ref_matches_explicit_recurrence():
    x = make_inputs(b=1, d=2, n=3, l=5)
    dt = torch.nn.functional.softplus(x["delta"] + x["delta_bias"][:, None])
    h = torch.zeros(2, 3)
    for t in range(5):
        dt_t, u_t = dt[0, :, t, None], x["u"][0, :, t, None]
        h = torch.exp(dt_t * x["A"]) * h + dt_t * x["B"][0, None, :, t] * u_t
        y = (h * x["C"][0, None, :, t]).sum(-1) + x["D"] * x["u"][0, :, t]
        torch.testing.assert_close(scan.selective_scan_ref(**x)[0, :, t], y, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("case", list(CASES))
def test_impl_matches_ref(impl, case):
    x = make_inputs(**CASES[case])
    ref = scan.selective_scan_ref(**x)
    y = scan.selective_scan(**x, impl=impl)
    assert y.shape == ref.shape and y.dtype == torch.float32
    assert torch.isfinite(y).all()
    assert rel_err(y, ref) < 1e-5, rel_err(y, ref)


@pytest.mark.parametrize("chunk", [1, 4, 36, 37, 64])
def test_chunked_any_chunk_length(chunk):
    x = make_inputs(l=37, delta_range=(-20.0, 20.0), a_range=(1e-3, 1e3))
    ref = scan.selective_scan_ref(**x)
    assert rel_err(scan.selective_scan_chunked(**x, chunk=chunk), ref) < 1e-5


@pytest.mark.parametrize("impl", IMPLS)
def test_no_softplus_no_bias_no_D(impl):
    x = make_inputs(delta_range=(0.0, 3.0))
    x.update(delta_bias=None, D=None)
    ref = scan.selective_scan_ref(**x, delta_softplus=False)
    assert rel_err(scan.selective_scan(**x, delta_softplus=False, impl=impl), ref) < 1e-5


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_inputs(impl, dtype):
    x = make_inputs(dtype=dtype, l=50)
    y = scan.selective_scan(**x, impl=impl)
    assert y.dtype == dtype
    # Reference on the same (rounded) inputs in fp32: the only extra error is the output rounding.
    ref = scan.selective_scan_ref(**{k: v.float() for k, v in x.items()})
    assert rel_err(y, ref) < 1e-2


@pytest.mark.parametrize("impl", IMPLS + ["ref"])
def test_non_contiguous_inputs(impl):
    """The mixer passes transposed views: delta from (b, l, d), B and C as slices of x_proj's (b, l, 48)."""
    b, d, n, l = 2, 8, 4, 23
    x = make_inputs(b=b, d=d, n=n, l=l)
    proj = torch.randn(b, l, 2 * n + 3)
    delta_bld = torch.randn(b, l, d)
    u_big = torch.randn(b, 2 * d, l)
    nc = dict(u=u_big[:, ::2], delta=delta_bld.transpose(1, 2), A=x["A"].t().contiguous().t(),
              B=proj[..., 3:3 + n].transpose(1, 2), C=proj[..., 3 + n:].transpose(1, 2),
              D=torch.randn(2 * d)[::2], delta_bias=x["delta_bias"])
    assert not any(t.is_contiguous() for k, t in nc.items() if k not in ("delta_bias",))
    ref = scan.selective_scan_ref(**{k: v.contiguous() for k, v in nc.items()})
    assert rel_err(scan.selective_scan(**nc, impl=impl), ref) < 1e-5


def test_chunked_gradcheck_float64():
    def check(chunk, fast_mode, **sizes):
        x = make_inputs(**sizes, delta_range=(-3.0, 3.0), a_range=(0.1, 10.0), dtype=torch.float64)
        names = list(x)

        def fn(*a):
            return scan.selective_scan_chunked(**dict(zip(names, a)), chunk=chunk)
        args = [x[k].double().requires_grad_() for k in names]
        assert torch.autograd.gradcheck(fn, args, fast_mode=fast_mode)

    check(3, False, b=1, d=2, n=3, l=7)  # full Jacobian, 3 chunks (last one padded)
    for chunk in (1, 4, 16):  # random projections: one step per chunk, several, a single chunk
        check(chunk, True, b=2, d=3, n=4, l=10)


@pytest.mark.parametrize("case", ["mild", "huge_decay", "long"])
def test_chunked_gradients_match_ref(case):
    x = make_inputs(**CASES[case])
    leaves = {k: v.clone().requires_grad_() for k, v in x.items()}
    w = torch.randn(x["u"].shape, generator=torch.Generator().manual_seed(1))
    grads = []
    for fn in (scan.selective_scan_ref, scan.selective_scan_chunked):
        for t in leaves.values():
            t.grad = None
        (fn(**leaves) * w).sum().backward()
        grads.append({k: t.grad.clone() for k, t in leaves.items()})
    for k in leaves:
        assert torch.isfinite(grads[1][k]).all(), k
        assert rel_err(grads[1][k], grads[0][k]) < 1e-4, (k, rel_err(grads[1][k], grads[0][k]))


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
@pytest.mark.parametrize("case", ["lanes", "lanes_huge_decay", "lanes_tiny_decay"])
@pytest.mark.parametrize("autocast", [False, True])
def test_numba_training_kernels_match_chunked_gradients(case, autocast):
    """The numba forward-with-states + backward kernels (CPU training) against the chunked autograd scan,
    for every input's gradient; under bf16 autocast too (the scan itself stays fp32)."""
    x = make_inputs(**CASES[case])
    w = torch.randn(x["u"].shape, generator=torch.Generator().manual_seed(1))
    outs, grads = [], []
    for impl in ("chunked", "numba"):
        leaves = {k: v.clone().requires_grad_() for k, v in x.items()}
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            y = scan.selective_scan(**leaves, impl=impl)
        (y.float() * w).sum().backward()
        outs.append(y.detach())
        grads.append({k: t.grad for k, t in leaves.items()})
    assert rel_err(outs[1], outs[0]) < 1e-5
    for k in x:
        assert torch.isfinite(grads[1][k]).all(), k
        assert rel_err(grads[1][k], grads[0][k]) < 1e-4, (k, rel_err(grads[1][k], grads[0][k]))


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_numba_training_kernel_failure_falls_back_to_chunked(monkeypatch, caplog):
    kernels.reset()
    from vmatcher_hloc.model import _scan_numba

    def broken(*a):
        raise RuntimeError("Failed in nopython mode pipeline")

    monkeypatch.setattr(_scan_numba, "scan_lanes", broken)
    x = make_inputs(d=16)
    u = x.pop("u").requires_grad_()
    with caplog.at_level(logging.WARNING, logger=kernels.__name__):
        y = scan.selective_scan(u, **x, impl="numba")
    y.sum().backward()
    assert "the kernel scan_with_states failed" in caplog.text and torch.isfinite(u.grad).all()
    assert rel_err(y, scan.selective_scan_ref(u.detach(), **x)) < 1e-5


def test_auto_uses_chunked_with_grad_then_grad_flows():
    x = make_inputs()
    u = x.pop("u").requires_grad_()
    y = scan.selective_scan(u, **x)
    y.sum().backward()
    assert u.grad is not None and torch.isfinite(u.grad).all()


class Spy:
    def __init__(self, monkeypatch):
        self.calls = []
        for name in ("_scan_cuda", "_scan_numba", "_scan_numba_grad", "selective_scan_chunked", "selective_scan_ref"):
            monkeypatch.setattr(scan, name, self._wrap(name, getattr(scan, name)))

    def _wrap(self, name, fn):
        def wrapped(*a, **k):
            self.calls.append(name)
            return fn(*a, **k)
        return wrapped


def fake_mamba(calls):
    def selective_scan_fn(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
                          return_last_state=False):
        assert delta.dtype == B.dtype == C.dtype == u.dtype
        assert A.dtype == D.dtype == delta_bias.dtype == torch.float32
        assert z is None and not return_last_state
        calls.append("mamba")
        return REF(u, delta, A, B, C, D, delta_bias, delta_softplus)
    return selective_scan_fn


def test_auto_dispatch(monkeypatch):
    x = make_inputs(l=12)
    spy = Spy(monkeypatch)
    mamba_calls = []

    # CPU, no grad -> numba (or chunked when numba is missing)
    scan.selective_scan(**x)
    assert spy.calls[-1] == ("_scan_numba" if HAS_NUMBA else "selective_scan_chunked")
    # CPU, gradients needed -> chunked when d is not a multiple of 16 (here 8), else the numba training
    # kernels; parameters that require grad under no_grad -> numba's inference kernel again
    params = {**x, "D": x["D"].clone().requires_grad_()}
    scan.selective_scan(**params)
    assert spy.calls[-1] == "selective_scan_chunked"
    wide = make_inputs(d=32, l=12)
    scan.selective_scan(**{**wide, "D": wide["D"].requires_grad_()})
    assert spy.calls[-1] == ("_scan_numba_grad" if HAS_NUMBA else "selective_scan_chunked")
    with torch.no_grad():
        scan.selective_scan(**params)
    assert spy.calls[-1] == ("_scan_numba" if HAS_NUMBA else "selective_scan_chunked")

    # "CUDA" tensors: mamba_ssm when importable (argument casts checked by the fake), else chunked
    monkeypatch.setattr(scan, "_is_cuda", lambda t: True)
    monkeypatch.setattr(scan, "_mamba_fn", lambda: fake_mamba(mamba_calls))
    xb = {**x, "u": x["u"].bfloat16(), "delta": x["delta"].double()}
    y = scan.selective_scan(**xb)
    assert spy.calls[-1] == "_scan_cuda" and mamba_calls == ["mamba"] and y.dtype == torch.bfloat16
    y = scan.selective_scan(**params)  # with grad: still the CUDA kernel (it has a backward)
    assert spy.calls[-1] == "_scan_cuda"
    monkeypatch.setattr(scan, "_mamba_fn", lambda: None)
    scan.selective_scan(**x)
    assert spy.calls[-1] == "selective_scan_chunked"
    with pytest.raises(ValueError, match="CPU"):
        scan.selective_scan(**x, impl="numba")


def test_kernels_switch_torch_makes_auto_chunked(monkeypatch):
    """kernels mode "torch": "auto" is the chunked scan on the CPU and on "CUDA" (mamba_ssm importable),
    and the compiled implementations cannot be asked for."""
    x = make_inputs(d=32, l=12)
    spy = Spy(monkeypatch)
    with kernels.use("torch"):
        scan.selective_scan(**x)
        scan.selective_scan(**{**x, "D": x["D"].clone().requires_grad_()})
        for impl in ("numba", "cuda"):
            with pytest.raises(ValueError, match="'torch'"):
                scan.selective_scan(**x, impl=impl)
    fake, mamba_calls = types.ModuleType("fake_mamba"), []
    fake.selective_scan_fn = fake_mamba(mamba_calls)
    monkeypatch.setitem(sys.modules, kernels.BACKENDS["scan_cuda"].module, fake)
    kernels.reset()
    monkeypatch.setattr(scan, "_is_cuda", lambda t: True)
    with kernels.use("torch"):
        scan.selective_scan(**x)
    assert spy.calls == ["selective_scan_chunked"] * 3 and not mamba_calls
    scan.selective_scan(**x)  # "auto": the (fake) mamba_ssm kernel
    assert spy.calls[-1] == "_scan_cuda" and mamba_calls == ["mamba"]


def test_explicit_impl_errors(monkeypatch):
    x = make_inputs(l=5)
    with pytest.raises(ValueError, match="unknown impl"):
        scan.selective_scan(**x, impl="fast")
    with pytest.raises(ValueError, match="CUDA"):
        scan.selective_scan(**x, impl="cuda")
    with pytest.raises(ValueError, match="autograd"):
        scan.selective_scan(**{**x, "u": x["u"].requires_grad_()}, impl="numba")
    with pytest.raises(ValueError, match="B must have shape"):
        scan.selective_scan(**{**x, "B": x["B"][:, :3]})


def test_cuda_impl_falls_back_when_mamba_missing(monkeypatch, caplog):
    x = make_inputs(l=9)
    monkeypatch.setattr(scan, "_is_cuda", lambda t: True)
    monkeypatch.setitem(sys.modules, kernels.BACKENDS["scan_cuda"].module, None)  # import -> ImportError
    kernels.reset()
    with caplog.at_level(logging.WARNING, logger=kernels.__name__):
        y = scan.selective_scan(**x, impl="cuda")
    assert "mamba_ssm" in caplog.text
    assert rel_err(y, scan.selective_scan_ref(**x)) < 1e-5


def test_fallback_when_numba_import_fails(monkeypatch, caplog):
    kernels.reset()
    monkeypatch.setitem(sys.modules, "vmatcher_hloc.model._scan_numba", None)  # import -> ImportError
    monkeypatch.delattr(sys.modules["vmatcher_hloc.model"], "_scan_numba", raising=False)
    x = make_inputs(delta_range=(-20.0, 20.0), a_range=(1.0, 1e3))
    spy = Spy(monkeypatch)
    with caplog.at_level(logging.WARNING, logger=kernels.__name__):
        y1 = scan.selective_scan(**x, impl="numba")
        y2 = scan.selective_scan(**x)
    assert spy.calls == ["_scan_numba", "selective_scan_chunked", "selective_scan_chunked"]
    assert caplog.text.count("_scan_numba is not importable") == 1  # warned once
    ref = scan.selective_scan_ref(**x)
    assert rel_err(y1, ref) < 1e-5 and rel_err(y2, ref) < 1e-5


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_fallback_when_numba_kernel_fails(monkeypatch, caplog):
    kernels.reset()
    from vmatcher_hloc.model import _scan_numba

    calls = []

    def broken(*a):
        calls.append(1)
        raise RuntimeError("Failed in nopython mode pipeline (step: nopython frontend)\nmore lines")

    monkeypatch.setattr(_scan_numba, "scan_rows", broken)
    monkeypatch.setattr(_scan_numba, "scan_lanes", broken)
    x = make_inputs()
    with caplog.at_level(logging.WARNING, logger=kernels.__name__):
        ys = [scan.selective_scan(**x, impl="numba")]
        n_calls = len(calls)
        ys.append(scan.selective_scan(**x, impl="numba"))
    assert n_calls >= 1 and len(calls) == n_calls  # not retried after the failure
    assert caplog.text.count("the kernel scan failed") == 1 and "more lines" not in caplog.text
    ref = scan.selective_scan_ref(**x)
    assert all(rel_err(y, ref) < 1e-5 for y in ys)


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_numba_expf_accuracy():
    import numpy as np
    from numba import njit

    from vmatcher_hloc.model._scan_numba import expf

    @njit
    def vexp(x):
        out = np.empty_like(x)
        for i in range(x.size):
            out[i] = expf(x[i])
        return out

    x = np.concatenate([np.linspace(-87.3, 88.0, 200_001), [-87.4, -100.0, -1e6, -np.inf, 0.0]])
    x = x.astype(np.float32)
    y = vexp(x).astype(np.float64)
    ex = np.exp(x.astype(np.float64))
    normal = ex > 1.2e-38
    assert np.max(np.abs(y[normal] - ex[normal]) / ex[normal]) < 3e-7
    assert np.all(y[~normal] == 0.0) and y[-1] == 1.0


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_numba_thread_split_is_exact():
    import numpy as np

    from vmatcher_hloc.model import _scan_numba

    x = make_inputs(b=2, d=5, n=4, l=30)
    dt = torch.nn.functional.softplus(x["delta"] + x["delta_bias"][:, None]).numpy()
    args = (x["u"].numpy(), dt, x["A"].numpy(), x["B"].transpose(1, 2).contiguous().numpy(),
            x["C"].transpose(1, 2).contiguous().numpy(), x["D"].numpy())
    outs = []
    for threads in (1, 2, 3, 64):
        out = np.full(x["u"].shape, np.nan, np.float32)
        _scan_numba.scan(*args, out, threads=threads)
        outs.append(out)
    assert all(np.array_equal(outs[0], o) for o in outs[1:])
    assert rel_err(torch.from_numpy(outs[0]), REF(**x)) < 1e-5


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_numba_lanes_kernel_thread_split_and_dispatch(monkeypatch):
    """Time-major channel blocks: any thread split gives the same bits, equal to the reference; the
    wrapper uses this kernel exactly when d is a multiple of LANES."""
    import numpy as np

    from vmatcher_hloc.model import _scan_numba

    x = make_inputs(b=2, d=3 * _scan_numba.LANES, n=16, l=40)
    dt = torch.nn.functional.softplus(x["delta"] + x["delta_bias"][:, None])
    args = (x["u"].transpose(1, 2).contiguous().numpy(), dt.transpose(1, 2).contiguous().numpy(),
            x["A"].numpy(), x["B"].transpose(1, 2).contiguous().numpy(),
            x["C"].transpose(1, 2).contiguous().numpy(), x["D"].numpy())
    outs = []
    for threads in (1, 2, 4, 64):
        out = np.full(args[0].shape, np.nan, np.float32)
        _scan_numba.scan(*args, out, threads=threads, time_major=True)
        outs.append(out)
    assert all(np.array_equal(outs[0], o) for o in outs[1:])
    assert rel_err(torch.from_numpy(outs[0]).transpose(1, 2), REF(**x)) < 1e-5

    used = []
    for name in ("scan_rows", "scan_lanes"):
        fn = getattr(_scan_numba, name)
        monkeypatch.setattr(_scan_numba, name, lambda *a, _fn=fn, _n=name: (used.append(_n), _fn(*a))[1])
    scan.selective_scan(**x, impl="numba")
    assert set(used) == {"scan_lanes"}
    used.clear()
    scan.selective_scan(**make_inputs(d=_scan_numba.LANES + 1), impl="numba")
    assert set(used) == {"scan_rows"}


def test_chunked_under_bf16_autocast_accumulates_in_fp32_and_backprops():
    """Training runs the scan inside a bf16 autocast region: the chunked path must not let autocast
    turn its fp32 products into bf16 (regression: backward crashed on a bf16 gradient)."""
    torch.manual_seed(0)
    b, d, n, length = 2, 16, 4, 50
    u = torch.randn(b, d, length).bfloat16().requires_grad_()
    delta = (torch.randn(b, d, length) * 0.5).bfloat16().requires_grad_()
    A = -torch.rand(d, n) * 3 - 0.5
    B = torch.randn(b, n, length).bfloat16().requires_grad_()
    C = torch.randn(b, n, length).bfloat16().requires_grad_()
    D = torch.rand(d)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = scan.selective_scan(u, delta, A, B, C, D, delta_bias=torch.zeros(d), delta_softplus=True,
                                impl="chunked")
    y.float().sum().backward()
    ref = scan.selective_scan_ref(u.float(), delta.float(), A, B.float(), C.float(), D, delta_bias=torch.zeros(d),
                                  delta_softplus=True)
    assert y.dtype == torch.bfloat16
    assert (y.float() - ref).abs().max() <= 0.01 * ref.abs().max()  # bf16 output rounding only
    assert all(t.grad is not None and torch.isfinite(t.grad.float()).all() for t in (u, delta, B, C))

"""Every fast path gives the plain path's result, the kernels switch selects them, and bf16 stays close to fp32."""

from __future__ import annotations

import importlib.util
import math

import pytest
import torch
import torch.nn.functional as F

from vmatcher_hloc import load_model
from vmatcher_hloc.config import CoarseMatchingConfig, FineMatchingConfig, get_config
from vmatcher_hloc.model import kernels
from vmatcher_hloc.model.backbone import VGGBackbone
from vmatcher_hloc.model.coarse import CoarseMatching
from vmatcher_hloc.model.common import join_halves, map_pair
from vmatcher_hloc.model.fine import (FineMatching, FinePreprocess, _up2, conv_float_output, gather_windows,
                                      upsampled_windows)
from vmatcher_hloc.model.mamba import MambaVisionMixer, selective_scan

from tests.helpers import FIXTURES

BF16 = dict(device_type="cpu", dtype=torch.bfloat16)
HAS_NUMBA = importlib.util.find_spec("numba") is not None


@pytest.fixture
def fresh_kernels():
    """Backends imported afresh, and forgotten again after the test (a test may make one fail)."""
    kernels.reset()
    yield
    kernels.reset()


def features_with_ties(seed: int, n: int = 2, length: int = 300, width: int = 260) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    f0, f1 = torch.randn(n, length, 256, generator=g), torch.randn(n, width, 256, generator=g)
    f1[:, 5] = f1[:, 17]  # duplicated columns: exact ties in rows
    f0[:, 40] = f0[:, 41]  # duplicated rows: exact ties in columns
    f1[:, 0] = f1[:, 47]  # a border cell tied with an interior one
    return f0, f1


@pytest.mark.parametrize("cached", [True, False])
@pytest.mark.parametrize("mode", ["full", "opt-fp32", "opt-bf16"])
def test_chunked_coarse_selection_equals_full_matrix(mode: str, cached: bool) -> None:
    skip, autocast = mode != "full", mode == "opt-bf16"
    thresholds = (0.0, 2e-5) if mode == "full" else (-1e9, 0.5)
    for seed, thr in enumerate(thresholds):
        cm = CoarseMatching(CoarseMatchingConfig(skip_softmax=skip, fp16matmul=skip, thr=thr), chunk_rows=37,
                            max_cached=2 ** 26 if cached else 0)
        f0, f1 = features_with_ties(seed)
        hw0, hw1 = (15, 20), (13, 20)
        with torch.autocast(**BF16, enabled=autocast), torch.no_grad():
            ref = cm.select(cm.similarity(f0, f1), hw0, hw1)
            new = cm.select_chunked(f0, f1, hw0, hw1)
        assert len(ref["i_ids"]) > 20
        for key in ("b_ids", "i_ids", "j_ids"):
            assert torch.equal(ref[key], new[key]), (mode, thr, key)
        if skip:
            assert torch.equal(ref["mconf"], new["mconf"])
        else:
            torch.testing.assert_close(new["mconf"], ref["mconf"], rtol=1e-5, atol=1e-10)


@pytest.mark.parametrize(("scale", "thr"), [(0.7, 0.01), (0.8, 0.1), (0.8, 0.3)])
def test_one_pass_full_selection_equals_full_matrix_and_two_pass(scale: float, thr: float, monkeypatch) -> None:
    """Full mode at thr >= ONE_PASS_MIN_THR keeps only the row-probability candidates: the same matches as
    the dual-softmax matrix and as the two-pass path, with many confidences just above the threshold,
    tied rows and columns and border cells."""
    from vmatcher_hloc.model import coarse

    g = torch.Generator().manual_seed(7)
    f0 = torch.randn(2, 300, 256, generator=g) * scale
    f1 = f0[:, torch.randperm(300, generator=g)[:260]] + torch.randn(2, 260, 256, generator=g) * scale * torch.rand(
        1, 260, 1, generator=g)
    f1[:, 5] = f1[:, 17]  # ties in rows
    f0[:, 40] = f0[:, 41]  # ties in columns
    hw0, hw1 = (15, 20), (13, 20)
    cm = CoarseMatching(CoarseMatchingConfig(thr=thr), chunk_rows=37)
    ref = cm.select(cm.similarity(f0, f1), hw0, hw1)
    one_pass = cm.select_chunked(f0, f1, hw0, hw1)
    monkeypatch.setattr(coarse, "ONE_PASS_MIN_THR", 2.0)
    two_pass = cm.select_chunked(f0, f1, hw0, hw1)
    assert len(ref["i_ids"]) > 60 and (ref["mconf"] < 2.7 * thr).sum() >= 5, ref["mconf"]
    for other in (ref, two_pass):
        for key in ("b_ids", "i_ids", "j_ids"):
            assert torch.equal(one_pass[key], other[key]), key
        torch.testing.assert_close(one_pass["mconf"], other["mconf"], rtol=1e-5, atol=1e-10)


@pytest.mark.parametrize("skip_softmax", [False, True])
def test_chunked_selection_takes_the_first_of_tied_mutual_maxima(skip_softmax: bool) -> None:
    """Row 0 has two equal columns, both maxima of their column (conf 0.5 each, or equal logits in Opt):
    select() keeps the first, and so do the one-pass full path and the Opt path."""
    f0 = torch.zeros(1, 2, 256)
    f1 = torch.zeros(1, 3, 256)
    f0[0, 0, 0], f0[0, 1, 1] = 16.0, 16.0
    f1[0, 0, 0] = f1[0, 1, 0] = f1[0, 2, 1] = 16.0
    cm = CoarseMatching(CoarseMatchingConfig(thr=-1e9 if skip_softmax else 0.2, border_rm=0,
                                             skip_softmax=skip_softmax))
    ref = cm.select(cm.similarity(f0, f1), (1, 2), (1, 3))
    assert ref["i_ids"].tolist() == [0, 1] and ref["j_ids"].tolist() == [0, 2]
    new = cm.select_chunked(f0, f1, (1, 2), (1, 3))
    for key in ("i_ids", "j_ids"):
        assert torch.equal(ref[key], new[key])
    torch.testing.assert_close(new["mconf"], ref["mconf"], rtol=1e-5, atol=0)


def test_logsumexp_helpers_with_far_below_maximum_logits() -> None:
    """The blockwise logsumexps clamp exp's argument (subnormal exps are 15-20x slower on the CPU): the
    result is still torch.logsumexp's, for logits spread over thousands (sharp dual-softmax features)."""
    from vmatcher_hloc.model.coarse import _logsumexp_rows, _OnlineLogSumExp

    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, 500, generator=g) * 400
    torch.testing.assert_close(_logsumexp_rows(x), torch.logsumexp(x, 1), rtol=0, atol=1e-4)
    online = _OnlineLogSumExp()
    for block in x.split(70):
        online.update(block)
    torch.testing.assert_close(online.result(), torch.logsumexp(x, 0), rtol=0, atol=1e-4)


@pytest.mark.parametrize("skip_softmax", [True, False])
def test_chunked_selection_when_the_first_row_maximum_is_not_its_columns(skip_softmax: bool) -> None:
    """Row 0 ties at columns 0 and 1, column 0's maximum is in row 1: the match of row 0 is column 1 (the
    first j that is both a row and a column maximum), which the chunked path finds on its tie path."""
    f0 = torch.zeros(1, 2, 256)
    f1 = torch.zeros(1, 2, 256)
    f0[0, 0, 0], f0[0, 1, 1] = 1.0, 2.0  # rows e1, 2 e2
    f1[0, 0, :2] = torch.tensor([1.0, 1.0])  # e1 + e2: logits 1 (row 0), 2 (row 1)
    f1[0, 1, :2] = torch.tensor([1.0, -1.0])  # e1 - e2: logits 1 (row 0), -2 (row 1)
    f0, f1 = f0 * 16, f1 * 16
    cm = CoarseMatching(CoarseMatchingConfig(skip_softmax=skip_softmax, fp16matmul=False, thr=-1e9 if skip_softmax
                                             else 0.0, border_rm=0), chunk_rows=1)
    ref = cm.select(cm.similarity(f0, f1), (1, 2), (1, 2))
    new = cm.select_chunked(f0, f1, (1, 2), (1, 2))
    assert ref["i_ids"].tolist() == [0, 1] and ref["j_ids"].tolist() == [1, 0]
    for key in ("i_ids", "j_ids"):
        assert torch.equal(ref[key], new[key])
    torch.testing.assert_close(new["mconf"], ref["mconf"], rtol=1e-5, atol=0)


def test_chunked_opt_selection_under_heavy_ties() -> None:
    """Near-constant features (random weights do this) give rows with hundreds of tied bf16 logits."""
    g = torch.Generator().manual_seed(3)
    base = torch.randn(6, 256, generator=g) * 4
    f0 = base[torch.randint(0, 6, (1, 300), generator=g)]
    f1 = base[torch.randint(0, 6, (1, 260), generator=g)]
    cm = CoarseMatching(CoarseMatchingConfig(skip_softmax=True, fp16matmul=True, thr=-1e9), chunk_rows=50)
    with torch.autocast(**BF16):
        ref = cm.select(cm.similarity(f0, f1), (15, 20), (13, 20))
        new = cm.select_chunked(f0, f1, (15, 20), (13, 20))
    assert len(ref["i_ids"]) > 50
    for key in ("i_ids", "j_ids", "mconf"):
        assert torch.equal(ref[key], new[key])


def test_forward_without_conf_matrix_equals_reference_path() -> None:
    """Fixture T (real images): VMatcher.forward(return_conf_matrix=False) == the conf_matrix path."""
    inputs = torch.load(FIXTURES / "parity_T" / "inputs.pt", weights_only=True)
    for opt in (False, True):
        matcher = load_model("vmatcher-t", weights=FIXTURES / "parity_T" / "vmatcher_T_random.ckpt", device="cpu",
                             precision="fp32", opt=opt, thr=5.0 if opt else 0.0, fp16matmul=False)
        ref = matcher.forward(inputs["diff/image0"], inputs["diff/image1"])
        new = matcher.forward(inputs["diff/image0"], inputs["diff/image1"], return_conf_matrix=False)
        assert "conf_matrix" not in new and len(new["i_ids"]) > 10
        for key in ("b_ids", "i_ids", "j_ids", "idx_l", "idx_r", "m_bids"):
            assert torch.equal(ref[key], new[key]), key
        for key in ("mconf", "mkpts0_f", "mkpts1_f"):
            torch.testing.assert_close(new[key], ref[key], rtol=1e-5, atol=1e-9)




@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
@pytest.mark.parametrize("size,pad", [(8, 0), (10, 1)])
def test_window_kernel_equals_up2(size: int, pad: int, dtype: torch.dtype) -> None:
    """Inference windows come from the numba kernel; they equal windows of the full up2 map, borders and
    zero padding included, for any thread split: bf16 bit for bit, float32 to 1-2 ulp (torch's vectorised
    sum order differs)."""
    from vmatcher_hloc.model import fine

    g = torch.Generator().manual_seed(3)
    half = torch.randn(2, 64, 24, 40, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
    cells = torch.randint(0, 60, (150,), generator=g)
    b = torch.randint(0, 2, (150,), generator=g)
    ref = gather_windows(_up2(half), b, cells, 10, size, 8, pad)
    with torch.inference_mode():
        assert fine._windows_kernel(half, b, torch.stack([cells // 10, cells % 10]), size, 8, pad) is not None
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            new = upsampled_windows(half, b, cells, 10, size, 8, pad)
            assert new.dtype == dtype and torch.equal(new == 0, ref == 0)
            torch.testing.assert_close(new, ref, rtol=0, atol=0 if dtype == torch.bfloat16 else 1e-6)
    torch.set_num_threads(2)


class KernelCalls:
    """Records the (backend, kernel) of every ``kernels.run`` call."""

    def __init__(self, monkeypatch):
        self.calls, run = [], kernels.run
        monkeypatch.setattr(kernels, "run", lambda name, kernel, *a, **k: (self.calls.append((name, kernel)),
                                                                             run(name, kernel, *a, **k))[1])

    def count(self, name: str, kernel: str) -> int:
        return self.calls.count((name, kernel))


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_bf16_window_kernel_failure_falls_back(monkeypatch, caplog, fresh_kernels) -> None:
    from vmatcher_hloc.model import _fine_numba

    def broken(*args):
        raise RuntimeError("Failed in nopython mode pipeline\nmore")

    monkeypatch.setattr(_fine_numba, "windows", broken)
    half = torch.randn(1, 64, 12, 16).bfloat16().contiguous(memory_format=torch.channels_last)
    cells, b = torch.arange(12), torch.zeros(12, dtype=torch.long)
    with torch.inference_mode(), caplog.at_level("WARNING"):
        got = [upsampled_windows(half, b, cells, 4, 10, 8, 1) for _ in range(2)]
    assert all(torch.equal(g, gather_windows(_up2(half), b, cells, 4, 10, 8, 1)) for g in got)
    assert caplog.text.count("the kernel windows failed") == 1 and "more" not in caplog.text
    assert kernels.module("fine") is None  # disabled for good


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_stage1_kernel_matches_torch_dual_softmax_up_to_near_ties(monkeypatch) -> None:
    """Inference takes stage 1 from the "fine" backend: the same argmax as torch's dual softmax, except
    where two entries of conf_matrix_f tie to within float32 rounding (there: equal conf values)."""
    matching = FineMatching(get_config("vmatcher-t").fine)
    g = torch.Generator().manual_seed(5)
    win0, win1 = torch.randn(700, 64, 64, generator=g) * 3, torch.randn(700, 100, 64, generator=g) * 3
    win1[:, 11:19] += 2 * win0[:, :8]  # some windows with a clear match
    win1[:, 30] = win1[:, 31]  # exact ties: equal pixels of image 1
    with torch.inference_mode():
        ref = matching._stage1_argmax(win0, win1, kernel=False)
        new = matching._stage1_argmax(win0, win1, kernel=True)
        assert kernels.applies("fine", win0, win1) is not None
        conf = matching._conf_f(win0, win1).flatten(1)
    differ = (ref != new).nonzero()[:, 0]
    assert len(differ) < 0.02 * len(ref)
    torch.testing.assert_close(conf[differ].gather(1, new[differ, None]), conf[differ].gather(1, ref[differ, None]),
                               rtol=2e-6, atol=0)
    blocks = math.ceil(len(win0) / matching.block)
    spy = KernelCalls(monkeypatch)
    with torch.inference_mode(), torch.autocast(**BF16):  # the bf16 inference path dispatches to the kernel
        idx, _ = matching._stage1_blocks(win0.bfloat16(), win1.bfloat16())
    assert spy.count("fine", "dual_softmax_argmax") == blocks and idx.shape == (700,)
    with torch.inference_mode():  # fp32 inference too
        idx, _ = matching._stage1_blocks(win0, win1)
    assert spy.count("fine", "dual_softmax_argmax") == 2 * blocks and torch.equal(idx, new)
    with kernels.use("torch"), torch.inference_mode():  # the switch: the PyTorch dual softmax
        idx, _ = matching._stage1_blocks(win0, win1)
    assert spy.count("fine", "dual_softmax_argmax") == 2 * blocks and torch.equal(idx, ref)


def test_backend_applies_by_device_autograd_and_switch() -> None:
    """The one decision: a backend without a backward (fine) stays off where an input needs a gradient,
    one with a backward (scan) does not; neither runs on another device or with the switch at "torch"."""
    x, w = torch.randn(3), torch.randn(3, requires_grad=True)
    with pytest.raises(ValueError, match="unknown kernels mode"):
        kernels.set_mode("numba")
    assert kernels.mode() == "auto"
    assert kernels.applies("scan_cuda", x) is None  # a CPU tensor
    if HAS_NUMBA:
        assert kernels.applies("fine", x) is not None and kernels.applies("scan", x, w) is not None
        assert kernels.applies("fine", x, w) is None
        with torch.no_grad():
            assert kernels.applies("fine", x, w) is not None  # no graph is recorded
    with kernels.use("torch"):
        assert kernels.mode() == "torch" and kernels.applies("fine", x) is None and kernels.applies("scan", x) is None
        with pytest.raises(ValueError, match="'torch'"):
            selective_scan(torch.randn(1, 16, 5), torch.randn(1, 16, 5), -torch.rand(16, 4), torch.randn(1, 4, 5),
                           torch.randn(1, 4, 5), None, impl="numba")
    assert kernels.mode() == "auto"


def test_kernels_switch_gives_the_same_matches_and_changes_the_path(monkeypatch) -> None:
    """Fixture T (real images, fp32): kernels="auto" runs the scan and fine backends (where numba is
    installed), kernels="torch" none of them, with the same matches."""
    inputs = torch.load(FIXTURES / "parity_T" / "inputs.pt", weights_only=True)
    matcher = load_model("vmatcher-t", weights=FIXTURES / "parity_T" / "vmatcher_T_random.ckpt", device="cpu",
                         precision="fp32", thr=0.0, fp16matmul=False)
    spy = KernelCalls(monkeypatch)
    out = {}
    for mode in ("auto", "torch"):
        with kernels.use(mode):
            out[mode] = matcher.forward(inputs["diff/image0"], inputs["diff/image1"], return_conf_matrix=False)
        out[mode]["calls"] = set(spy.calls)
        spy.calls.clear()
    auto, torch_only = out["auto"], out["torch"]
    if HAS_NUMBA:
        assert {("scan", "scan"), ("fine", "windows"), ("fine", "dual_softmax_argmax")} <= auto["calls"]
    assert torch_only["calls"] == set() and len(auto["i_ids"]) > 10
    for key in ("b_ids", "i_ids", "j_ids", "idx_l", "idx_r"):
        assert torch.equal(auto[key], torch_only[key]), key
    for key in ("mconf", "mkpts0_f", "mkpts1_f"):
        torch.testing.assert_close(auto[key], torch_only[key], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("size,pad", [(8, 0), (10, 1)])
def test_upsampled_windows_equal_windows_of_full_map(size: int, pad: int) -> None:
    half = torch.randn(2, 8, 12, 16, requires_grad=True)  # coarse grid 3 x 4: every cell touches a border
    cells = torch.arange(12).repeat(2)
    b = torch.arange(2).repeat_interleave(12)
    ref = gather_windows(_up2(half), b, cells, 4, size, 8, pad)
    new = upsampled_windows(half, b, cells, 4, size, 8, pad)
    torch.testing.assert_close(new, ref, rtol=0, atol=1e-6)
    g_ref, = torch.autograd.grad(ref.square().sum(), half)
    g_new, = torch.autograd.grad(new.square().sum(), half)
    torch.testing.assert_close(g_new, g_ref, rtol=0, atol=1e-5)
    half_bf16 = half.detach().bfloat16().contiguous(memory_format=torch.channels_last)
    assert torch.equal(upsampled_windows(half_bf16, b, cells, 4, size, 8, pad),
                       gather_windows(_up2(half_bf16), b, cells, 4, size, 8, pad))


def test_fine_preprocess_fused_equals_plain() -> None:
    torch.manual_seed(0)
    plain = FinePreprocess().eval()
    for seq in (plain.layer2_outconv2, plain.layer1_outconv2):  # non-trivial BN statistics
        seq[1].running_mean.uniform_(-0.5, 0.5), seq[1].running_var.uniform_(0.5, 2), seq[1].weight.data.uniform_(0.5, 2)
    fused = FinePreprocess().eval()
    fused.load_state_dict(plain.state_dict())
    fused.fuse()
    feat_c, x2, x1 = torch.randn(1, 256, 3, 4) / 16, torch.randn(1, 128, 6, 8), torch.randn(1, 64, 12, 16)
    with torch.no_grad():
        ref = plain.fine_map(feat_c, x2, x1)
        torch.testing.assert_close(fused.fine_map(feat_c, x2, x1), ref, rtol=0, atol=1e-4 * ref.abs().max().item())


def test_fine_matching_blocks_equal_full_matrices() -> None:
    torch.manual_seed(0)
    fm = FineMatching(FineMatchingConfig(), block=37)
    win0, win1 = torch.randn(100, 64, 64), torch.randn(100, 100, 64)
    k0, k1 = torch.rand(100, 2) * 100, torch.rand(100, 2) * 100
    ref = fm(win0, win1, k0, k1, 2.0, 2.0, return_matrices=True)
    new = fm(win0, win1, k0, k1, 2.0, 2.0, return_matrices=False)
    assert set(ref) - set(new) == {"conf_matrix_f", "sim_matrix_ff"}
    for key in new:
        torch.testing.assert_close(new[key], ref[key], rtol=0, atol=1e-5)


def test_gated_mlp_split_weights_equal_the_reference_chunks() -> None:
    """fc1 as two weight halves (inference in place, training out of place) = fc1 then chunk."""
    from vmatcher_hloc.model.mlp import GatedMLP

    torch.manual_seed(1)
    mlp = GatedMLP()
    x = torch.randn(2, 300, 256, requires_grad=True)
    a, gate = mlp.fc1(x).chunk(2, dim=-1)
    ref = mlp.fc2(a * F.silu(gate))
    g_ref = torch.autograd.grad(ref.square().sum(), [x, mlp.fc1.weight])
    out = mlp.forward_single(x)
    g_out = torch.autograd.grad(out.square().sum(), [x, mlp.fc1.weight])
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    for g, r in zip(g_out, g_ref):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(mlp.forward_single(x), ref, rtol=1e-5, atol=1e-6)


def reference_mixer(m: MambaVisionMixer, u: torch.Tensor) -> torch.Tensor:
    """The mixer as first written (token-major projections, two conv1d, dt_proj with its bias)."""
    xz = m.in_proj(u).transpose(1, 2)
    x, z = xz.chunk(2, dim=1)
    x, z = F.silu(m.conv1d_x(x)), F.silu(m.conv1d_z(z))
    dt_low, B, C = m.x_proj(x.transpose(1, 2)).split([m.cfg.dt_rank, m.cfg.d_state, m.cfg.d_state], dim=-1)
    dt = m.dt_proj(dt_low)
    y = selective_scan(x, dt.transpose(1, 2), -torch.exp(m.A_log.float()), B.transpose(1, 2), C.transpose(1, 2),
                       m.D.float(), delta_bias=m.dt_proj.bias.float(), delta_softplus=True)
    return m.out_proj(torch.cat([y, z], dim=1).transpose(1, 2))


def test_channel_first_mamba_mixer_equals_reference_formulation() -> None:
    torch.manual_seed(0)
    mixer = MambaVisionMixer(get_config("vmatcher-t").mamba).eval()
    u = torch.randn(2, 120, 256)
    with torch.no_grad():
        ref = reference_mixer(mixer, u)
        torch.testing.assert_close(mixer.forward_single(u), ref, rtol=0, atol=1e-5)
        with torch.autocast(**BF16):
            out = mixer.forward_single(u)
        assert (out.float() - ref).abs().max() < 0.05 * ref.abs().max()
    ug = u.clone().requires_grad_()
    g_new, = torch.autograd.grad(mixer.forward_single(ug).sum(), ug)
    g_ref, = torch.autograd.grad(reference_mixer(mixer, ug).sum(), ug)
    torch.testing.assert_close(g_new, g_ref, rtol=0, atol=1e-5)


def test_join_halves_is_a_view_only_for_consecutive_halves() -> None:
    x = torch.randn(4, 5, 6, 7).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        joined = join_halves(x[:2], x[2:])
        assert joined.data_ptr() == x.data_ptr() and torch.equal(joined, x)
        swapped = join_halves(x[2:], x[:2])
        assert torch.equal(swapped, torch.cat([x[2:], x[:2]]))
        gap = join_halves(x[:1], x[2:3])
        assert torch.equal(gap, torch.cat([x[:1], x[2:3]])) and gap.data_ptr() != x.data_ptr()
    a, b = map_pair(lambda t: t * 2, torch.ones(1, 3, requires_grad=True), torch.zeros(1, 3))
    assert a.requires_grad and torch.equal(a, torch.full((1, 3), 2.0)) and torch.equal(b, torch.zeros(1, 3))


def test_backbone_fused_equals_unfused() -> None:
    torch.manual_seed(0)
    plain = VGGBackbone().eval()
    fused = VGGBackbone().eval()
    fused.load_state_dict(plain.state_dict())
    fused.fuse()
    image = torch.rand(1, 1, 64, 48)
    with torch.no_grad():
        ref, out = plain(image), fused(image.contiguous(memory_format=torch.channels_last))
    for key in ref:
        torch.testing.assert_close(out[key], ref[key], rtol=0, atol=1e-4)


@pytest.mark.parametrize("train", [False, True])
def test_backbone_first_block_runs_in_float32_under_bf16_autocast(train: bool) -> None:
    """block_1 computes in float32 and its result is rounded to bf16 once, by block_2's bf16 conv: the bf16
    rounding of its *inputs* cost homography accuracy with the shipped weights."""
    torch.manual_seed(0)
    backbone = VGGBackbone().train(train)
    if not train:
        backbone.eval().fuse()
    seen = {}
    backbone.block_1.register_forward_hook(lambda mod, args, out: seen.update(inp=args[0].dtype, out=out.dtype))
    image = torch.rand(1, 1, 64, 48).contiguous(memory_format=torch.channels_last)
    with torch.set_grad_enabled(train), torch.autocast(**BF16):
        out = backbone(image)
    assert seen == {"inp": torch.float32, "out": torch.float32}
    assert out["feats_x1"].dtype == torch.bfloat16  # the other blocks stay bf16


def test_bf16_matches_stay_close_to_fp32() -> None:
    """Fixture T (real images, but random weights: flat fine-level scores, so only a loose bound):
    bf16 keeps most coarse matches and reproduces over half of the fp32 matches within 1 px."""
    inputs = torch.load(FIXTURES / "parity_T" / "inputs.pt", weights_only=True)
    ckpt = FIXTURES / "parity_T" / "vmatcher_T_random.ckpt"
    out = {p: load_model("vmatcher-t", weights=ckpt, device="cpu", precision=p, thr=0.0, fp16matmul=False)
           .match_tensors(inputs["diff/image0"], inputs["diff/image1"]) for p in ("fp32", "bf16")}
    k0, k1 = out["fp32"]["keypoints0"], out["fp32"]["keypoints1"]
    b0, b1 = out["bf16"]["keypoints0"], out["bf16"]["keypoints1"]
    assert len(k0) > 20 and math.isclose(len(b0), len(k0), rel_tol=0.2)
    coarse = (torch.cdist(k0, b0) <= 4 * math.sqrt(2)).any(1).float().mean()  # same coarse cell in image 0
    dist = torch.cdist(k0, b0) + torch.cdist(k1, b1)  # a match is reproduced if both ends are within 1 px
    assert coarse >= 0.8 and (dist.min(1).values <= 1.0).float().mean() >= 0.5, coarse


def test_conv_float_output_is_the_float32_conv_of_the_bf16_operands() -> None:
    """Under bf16 autocast: the float32 conv of the bf16-rounded input and weights, 100x closer to it than
    the plain bf16 conv, with and without autograd; elsewhere the plain conv."""
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(32, 16, 3, padding=1, bias=False)
    x = torch.randn(2, 32, 10, 14).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        ref = F.conv2d(x.bfloat16().double(), conv.weight.bfloat16().double(), padding=1)
        with torch.autocast(**BF16):
            out, plain = conv_float_output(conv, x), conv(x)
        assert out.dtype == torch.float32 and out.shape == ref.shape
        scale = ref.abs().max().item()
        err, plain_err = ((out - ref).abs().max() / scale).item(), ((plain - ref).abs().max() / scale).item()
        assert err < 2e-5 and plain_err > 100 * err, (err, plain_err)
        assert torch.equal(conv_float_output(conv, x), conv(x))  # fp32: the plain conv
    with torch.autocast(**BF16):
        y = conv_float_output(conv, x)  # autograd: the same values, differentiable
    assert y.requires_grad and torch.equal(y, out)
    y.sum().backward()
    assert conv.weight.grad is not None


def test_fused_onednn_convs_never_run_where_a_weight_needs_its_gradient() -> None:
    """The oneDNN post-op kernels have no backward: with a trainable conv fed by a frozen (no-grad) input, the
    plain ops must run, so the weight's gradient equals PyTorch's."""
    from torch import nn

    from vmatcher_hloc.model.common import conv_act, conv_add

    torch.manual_seed(0)
    conv = nn.Conv2d(8, 8, 3, padding=1)
    x = torch.randn(1, 8, 12, 12).contiguous(memory_format=torch.channels_last)
    other = torch.randn(1, 8, 12, 12)
    for fused, plain in ((lambda: conv_act(conv, x, "leaky_relu", 0.1), lambda: torch.nn.functional.leaky_relu(conv(x), 0.1)),
                         (lambda: conv_add(conv, x, other), lambda: conv(x) + other)):
        conv.zero_grad()
        fused().square().sum().backward()
        got = conv.weight.grad.clone()
        conv.zero_grad()
        plain().square().sum().backward()
        torch.testing.assert_close(got, conv.weight.grad)


@pytest.mark.parametrize("subpixel", ["reference", "softargmax"])
def test_fine_stage_in_blocks_equals_all_windows_at_once(subpixel: str) -> None:
    """Inference runs the fine stage ``fine_matching.block`` matches at a time (windows, then their matching);
    with blocks of 7 (many blocks, a short last one) the keypoints are those of the path that builds every
    window at once (``return_fine_matrices=True``), for both sub-pixel modes and per-match scales."""
    inputs = torch.load(FIXTURES / "parity_T" / "inputs.pt", weights_only=True)
    matcher = load_model("vmatcher-t", weights=FIXTURES / "parity_T" / "vmatcher_T_random.ckpt", device="cpu",
                         precision="fp32", thr=0.0, fp16matmul=False, subpixel=subpixel)
    net = matcher.net
    net.fine_matching.block = 7
    image0, image1 = inputs["diff/image0"], inputs["diff/image1"]
    scale = torch.tensor([[1.5, 2.0]])
    with torch.inference_mode():
        blocked = net(image0, image1, scale0=scale, scale1=scale, return_conf_matrix=False)
        whole = net(image0, image1, scale0=scale, scale1=scale, return_conf_matrix=False,
                    return_fine_matrices=True)
    assert len(blocked["mkpts0_f"]) > 3 * net.fine_matching.block and len(blocked["mkpts0_f"]) % 7
    for key in ("mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f", "idx_l", "idx_r"):
        torch.testing.assert_close(blocked[key], whole[key], rtol=0, atol=1e-4, msg=key)


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_coarse_kernel_one_pass_equals_torch_and_falls_back(monkeypatch, caplog, fresh_kernels) -> None:
    """Full mode's one-pass selection takes each block's log-normalisers and candidates from the "coarse"
    backend: the same matches as the PyTorch path (confidences within float32 rounding of the sums); when
    the column kernel fails, torch folds that block's columns instead and the matches stay the same."""
    from vmatcher_hloc.model import _coarse_numba

    g = torch.Generator().manual_seed(3)
    f0 = torch.randn(1, 500, 256, generator=g) * 0.8
    f1 = f0[:, torch.randperm(500, generator=g)[:450]] + 0.5 * torch.randn(1, 450, 256, generator=g)
    f1[:, 5] = f1[:, 17]  # ties in rows
    cm = CoarseMatching(CoarseMatchingConfig(thr=0.1), chunk_rows=64)
    hw0, hw1 = (20, 25), (18, 25)
    spy = KernelCalls(monkeypatch)
    with torch.inference_mode():
        new = cm.select_chunked(f0, f1, hw0, hw1)
        blocks = math.ceil(500 / 64)
        assert spy.count("coarse", "row_candidates") == blocks == spy.count("coarse", "column_logsumexp")
        with kernels.use("torch"):
            ref = cm.select_chunked(f0, f1, hw0, hw1)
        assert spy.count("coarse", "row_candidates") == blocks and len(ref["i_ids"]) > 50

        def broken(*args):
            raise RuntimeError("Failed in nopython mode pipeline")

        monkeypatch.setattr(_coarse_numba, "column_logsumexp", broken)
        with caplog.at_level("WARNING"):
            fallback = cm.select_chunked(f0, f1, hw0, hw1)
    assert "the kernel column_logsumexp failed" in caplog.text and kernels.module("coarse") is None
    for got in (new, fallback):
        for key in ("b_ids", "i_ids", "j_ids"):
            assert torch.equal(got[key], ref[key]), key
        torch.testing.assert_close(got["mconf"], ref["mconf"], rtol=1e-5, atol=1e-10)


def test_half_map_at_windows_equal_the_dense_map() -> None:
    """The half-resolution convs on one crop per window give the dense map's windows (float32 rounding),
    at the map's corners and edges too (its zero padding and up2 clamping), for a batch of two images."""
    from vmatcher_hloc.model.fine import upsampled_windows

    torch.manual_seed(0)
    net = FinePreprocess().eval()
    net.fuse()
    hc, wc = 11, 14
    feat_c, x2, x1 = (torch.randn(2, c, hc * k, wc * k) for c, k in ((256, 1), (128, 2), (64, 4)))
    b = torch.tensor([0, 0, 1, 1, 1, 0, 1])
    cells = torch.tensor([0, wc - 1, hc * wc - 1, (hc - 1) * wc, 5 * wc + 7, 3 * wc, 2 * wc + 1])
    with torch.inference_mode():
        dense = net.half_map(feat_c, x2, x1)
        crops = net.half_map_at(feat_c, x2, x1, b, cells, wc, block=3)  # several blocks
        for size, pad in ((8, 0), (10, 1)):
            torch.testing.assert_close(upsampled_windows(crops, b, cells, wc, size, 8, pad),
                                       upsampled_windows(dense, b, cells, wc, size, 8, pad), rtol=0, atol=1e-4)
        assert float(crops.abs().sum()) < 0.5 * float(dense.abs().sum())  # only the windows' pixels computed


def test_fine_crops_are_chosen_by_window_density(monkeypatch) -> None:
    """Inference takes the crops where an image has few windows for its size (float32 CPU, no autocast, no
    gradient); the keypoints are those of the dense map."""
    from vmatcher_hloc.model import fine

    x1 = torch.zeros(1, 64, 96, 128)
    assert fine.crops_pay(x1, 96) and not fine.crops_pay(x1, 96 * 128 // fine.CROP_PIXELS_PER_WINDOW + 1)
    assert not fine.crops_pay(x1, 0) and not fine.crops_pay(x1.bfloat16(), 10)
    assert not fine.crops_pay(x1.requires_grad_(), 10)
    with torch.autocast(**BF16):
        assert not fine.crops_pay(torch.zeros(1, 64, 96, 128), 10)
    inputs = torch.load(FIXTURES / "parity_T" / "inputs.pt", weights_only=True)
    matcher = load_model("vmatcher-t", weights=FIXTURES / "parity_T" / "vmatcher_T_random.ckpt", device="cpu",
                         precision="fp32", thr=0.0, fp16matmul=False)
    calls = []
    real = fine.FinePreprocess.half_map_at
    monkeypatch.setattr(fine.FinePreprocess, "half_map_at", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    out = {}
    for name, pixels in (("crops", 1), ("dense", 10 ** 9)):
        monkeypatch.setattr(fine, "CROP_PIXELS_PER_WINDOW", pixels)
        out[name] = matcher.forward(inputs["diff/image0"], inputs["diff/image1"], return_conf_matrix=False)
        assert len(calls) == 2  # both images by crops in the first run, none in the second
    assert len(out["crops"]["mkpts0_f"]) > 20
    for key in ("i_ids", "j_ids", "idx_l", "idx_r"):
        assert torch.equal(out["crops"][key], out["dense"][key]), key
    torch.testing.assert_close(out["crops"]["mkpts1_f"], out["dense"]["mkpts1_f"], rtol=0, atol=1e-3)


def _nhwc(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed)).contiguous(
        memory_format=torch.channels_last)


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
@pytest.mark.parametrize("act", ["none", "relu", "leaky_relu"])
def test_winograd_conv_equals_the_direct_conv(act: str, monkeypatch) -> None:
    """F(4x4, 3x3) against the float64 direct convolution: sides that are not multiples of 4, a batch of
    two, several tile blocks with a partial last one, each activation; the result stays NHWC."""
    from vmatcher_hloc.model import common

    monkeypatch.setattr(common, "WINOGRAD_TILES_PER_BLOCK", 42)  # 37 x 53: blocks of 3, 3, 3, 1 tile rows
    torch.manual_seed(1)
    conv = torch.nn.Conv2d(128, 96, 3, 1, 1).eval()
    for shape in ((2, 128, 37, 53), (1, 128, 5, 3), (1, 128, 16, 16)):
        x = _nhwc(*shape)
        with torch.no_grad():
            got = common.winograd_conv3x3(conv, x, act, 0.1)
            ref = F.conv2d(x.double(), conv.weight.double(), conv.bias.double(), padding=1)
        ref = {"none": ref, "relu": F.relu(ref), "leaky_relu": F.leaky_relu(ref, 0.1)}[act]
        assert got is not None and got.is_contiguous(memory_format=torch.channels_last)
        err = float((got.double() - ref).abs().max() / ref.abs().max())
        assert err < 3e-5, (shape, err)


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_winograd_applies_only_where_it_pays_and_follows_weight_updates(monkeypatch) -> None:
    from vmatcher_hloc.model import common
    from vmatcher_hloc.model.common import winograd_conv3x3, winograd_pays

    monkeypatch.setattr(common, "WINOGRAD_MIN_CHANNELS", 128)  # the AVX-512 threshold (AVX2 CPUs: 64)
    conv = torch.nn.Conv2d(128, 128, 3, 1, 1).eval()
    x = _nhwc(1, 128, 12, 12)
    with torch.no_grad():
        assert winograd_pays(conv, x)
        assert not winograd_pays(conv, x.contiguous())  # NCHW
        assert not winograd_pays(torch.nn.Conv2d(64, 128, 3, 1, 1), _nhwc(1, 64, 12, 12))  # too few inputs
        monkeypatch.setattr(common, "WINOGRAD_MIN_CHANNELS", 64)
        assert winograd_pays(torch.nn.Conv2d(64, 128, 3, 1, 1), _nhwc(1, 64, 12, 12))
        monkeypatch.setattr(common, "WINOGRAD_MIN_CHANNELS", 128)
        assert not winograd_pays(torch.nn.Conv2d(128, 128, 3, 2, 1), x)  # stride 2
        assert not winograd_pays(torch.nn.Conv2d(128, 128, 1), x)
        assert not winograd_pays(conv, x.bfloat16())
        with torch.autocast(**BF16):
            assert not winograd_pays(conv, x)
        with kernels.use("torch"):
            assert not winograd_pays(conv, x)
        assert not winograd_pays(conv, _nhwc(1, 96, 12, 12))  # the direct conv raises on wrong channels
        assert not winograd_pays(conv, x[:, :, :0])  # empty
        before = winograd_conv3x3(conv, x)
        conv.weight.mul_(2.0)  # in place: the cached transformed kernel must not be reused
        after = winograd_conv3x3(conv, x)
        conv.weight.data.mul_(0.5)  # a write that bumps no version counter
        again = winograd_conv3x3(conv, x)
        torch.testing.assert_close(after - conv.bias[:, None, None], 2 * (before - conv.bias[:, None, None]),
                                   rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(again, before, rtol=1e-5, atol=1e-5)
    assert not winograd_pays(conv, x)  # conv.weight needs its gradient outside no_grad
    with torch.inference_mode():  # weights made in inference mode have no version counter
        frozen = torch.nn.Conv2d(128, 128, 3, 1, 1).eval()
        got = winograd_conv3x3(frozen, x)
        torch.testing.assert_close(got, F.conv2d(x, frozen.weight, frozen.bias, padding=1), rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_winograd_kernel_failure_falls_back_to_the_direct_conv(monkeypatch, caplog, fresh_kernels) -> None:
    from vmatcher_hloc.model import _winograd_numba
    from vmatcher_hloc.model.common import conv_act

    def broken(*args):
        raise RuntimeError("Failed in nopython mode pipeline")

    conv = torch.nn.Conv2d(128, 64, 3, 1, 1).eval()
    x = _nhwc(1, 128, 20, 24)
    monkeypatch.setattr(_winograd_numba, "output_transform", broken)
    with torch.no_grad(), caplog.at_level("WARNING"):
        got = conv_act(conv, x, "relu")
    assert "the kernel output_transform failed" in caplog.text and kernels.module("winograd") is None
    torch.testing.assert_close(got, F.relu(F.conv2d(x, conv.weight, conv.bias, padding=1)), rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not HAS_NUMBA, reason="numba missing")
def test_winograd_path_keeps_the_matches(monkeypatch) -> None:
    """The shipped weights on a textured synthetic pair (fp32, NHWC): the backbone's and the fine maps' 3x3
    convs go through Winograd, and the matches are those of oneDNN's direct convs (ids equal, keypoints
    within 1e-3 px)."""
    from vmatcher_hloc.model import common
    from vmatcher_hloc.synthetic import make_scene

    scene = make_scene(num_views=2, image_size=(320, 240), seed=3)
    gray = [scene.render(i)[0].mean(axis=2, dtype="float32") / 255.0 for i in range(2)]
    images = [torch.from_numpy(g)[None, None].contiguous(memory_format=torch.channels_last) for g in gray]
    matcher = load_model("vmatcher-t", weights="shipped", device="cpu", precision="fp32")
    ran, real = [], common.winograd_conv3x3

    def spy(conv, x, *args):
        y = real(conv, x, *args)
        ran.append((conv.in_channels, conv.out_channels, x.shape[0], y is not None))
        return y

    monkeypatch.setattr(common, "winograd_conv3x3", spy)
    out = {}
    # backbone blocks 5, 6, 8, 9 (both images at once) and the 4 fine convs per image; from 64 inputs on
    # also blocks 2 and 3
    from_128 = [(128, 128, 2)] * 2 + [(256, 256, 2)] * 2 + [(256, 256, 1), (256, 128, 1), (128, 128, 1),
                                                            (128, 64, 1)] * 2
    expected = {"winograd64": sorted(from_128 + [(64, 64, 2)] * 2), "winograd128": sorted(from_128), "direct": []}
    for name, channels in (("winograd64", 64), ("winograd128", 128), ("direct", 10 ** 9)):
        monkeypatch.setattr(common, "WINOGRAD_MIN_CHANNELS", channels)
        with torch.inference_mode():
            out[name] = matcher.net(*images)
        taken = sorted((i, o, n) for i, o, n, used in ran if used)
        ran.clear()
        assert taken == expected[name], (name, taken)
    assert len(out["direct"]["i_ids"]) > 200
    for name in ("winograd64", "winograd128"):
        for key in ("b_ids", "i_ids", "j_ids"):
            assert torch.equal(out[name][key], out["direct"][key]), (name, key)
        torch.testing.assert_close(out[name]["mkpts1_f"], out["direct"]["mkpts1_f"], rtol=0, atol=1e-3)


# ---------------------------------------------------------------------------------------------------------------
# kept scratch buffers and the fused 1x1 conv + up2

@pytest.mark.skipif(not HAS_NUMBA, reason="the fine kernels need numba")
@pytest.mark.parametrize("batch", [1, 2])
def test_conv1x1_add_up2_equals_conv_add_of_up2(batch: int, monkeypatch) -> None:
    from vmatcher_hloc.model import fine
    from vmatcher_hloc.model.common import conv_add

    torch.manual_seed(0)
    conv = torch.nn.Conv2d(16, 24, 1, bias=False).eval()
    cl = torch.channels_last
    x = torch.randn(batch, 16, 10, 14).contiguous(memory_format=cl)
    y = torch.randn(batch, 24, 5, 7).contiguous(memory_format=cl)
    calls = []
    real = kernels.run
    monkeypatch.setattr(kernels, "run", lambda name, kernel, *a, **k: (calls.append(kernel), real(name, kernel, *a, **k))[1])
    buffer = torch.empty(batch, 24, 10, 14).contiguous(memory_format=cl)
    with torch.inference_mode():
        ref = conv_add(conv, x, _up2(y))
        new = fine.conv1x1_add_up2(conv, x, y, buffer)
        fresh = fine.conv1x1_add_up2(conv, x, y)
    assert calls.count("add_up2") == 2 * batch  # the kernel ran, once per image
    assert new.data_ptr() == buffer.data_ptr() and fresh.data_ptr() != buffer.data_ptr()
    torch.testing.assert_close(new, ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(fresh, ref, rtol=0, atol=1e-5)
    x.requires_grad_(True)  # autograd: the plain path
    torch.testing.assert_close(fine.conv1x1_add_up2(conv, x, y).detach(), ref, rtol=0, atol=1e-5)


def test_scratch_buffers_are_kept_per_name_and_thread_above_the_mmap_threshold() -> None:
    import copy
    import pickle
    import threading

    from vmatcher_hloc.model.common import MMAP_THRESHOLD_BYTES, ScratchBuffers

    scratch = ScratchBuffers()
    x = torch.zeros(1, 1, 4, 4)
    get = scratch.for_inputs(x)
    assert get("a", (1, 8, 16, 16)) is None  # small: glibc's heap reuses it anyway
    big = (1, 64, 256, MMAP_THRESHOLD_BYTES // (4 * 64 * 256) + 8)
    a = get("a", big)
    assert a.shape == big and a.is_contiguous(memory_format=torch.channels_last)
    assert get("a", big).data_ptr() == a.data_ptr() and get("b", big).data_ptr() != a.data_ptr()
    smaller, larger = (1, 64, 256, big[3] - 4), (1, 64, 256, big[3] + 4)
    assert get("a", smaller).data_ptr() == a.data_ptr()  # a view of the kept storage
    assert get("a", larger).numel() == 64 * 256 * larger[3]  # grown
    a = get("a", big)
    other = []
    thread = threading.Thread(target=lambda: other.append(get("a", big).data_ptr()))
    thread.start()
    thread.join()
    assert other[0] != a.data_ptr()
    assert scratch.for_inputs(x.requires_grad_(True))("a", big) is None  # autograd: nothing kept
    assert scratch.for_inputs(x.detach().bfloat16())("a", big) is None
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert scratch.for_inputs(x.detach())("a", big) is None
    module = VGGBackbone()
    module.scratch = scratch
    assert copy.deepcopy(module).scratch._store == {} and pickle.loads(pickle.dumps(module)).scratch._store == {}
    assert len(scratch._store) == 3


def test_kept_buffers_give_the_same_maps_and_leave_earlier_outputs_intact(monkeypatch) -> None:
    """With every intermediate kept (threshold 0), the backbone and the fine maps equal the plain path's, and
    a second forward does not change what the first returned (the taps and the maps are never scratch)."""
    from vmatcher_hloc.model import common

    torch.manual_seed(0)
    backbone, fine_pre = VGGBackbone().eval(), FinePreprocess().eval()
    backbone.fuse(), fine_pre.fuse()
    cl = torch.channels_last
    images = [torch.rand(2, 1, 64, 96).contiguous(memory_format=cl) for _ in range(2)]

    def run() -> list:
        outs = []
        with torch.inference_mode():
            for image in images:
                f = backbone(image)
                c = f["feats_c"][:1]
                outs.append((f, fine_pre.half_map(c, f["feats_x2"][:1], f["feats_x1"][:1])))
        return outs

    monkeypatch.setattr(common, "MMAP_THRESHOLD_BYTES", 10 ** 12)
    plain = run()
    monkeypatch.setattr(common, "MMAP_THRESHOLD_BYTES", 0)
    kept = run()
    assert len(backbone.scratch._store) == 2 and len(fine_pre.scratch._store) == 2  # slots a and b each
    for (f_plain, h_plain), (f_kept, h_kept) in zip(plain, kept):
        for key in f_plain:
            torch.testing.assert_close(f_kept[key], f_plain[key], rtol=0, atol=1e-5)
        torch.testing.assert_close(h_kept, h_plain, rtol=0, atol=1e-4 * h_plain.abs().max().item())


def test_one_set_of_kept_buffers_serves_the_model_and_keeps_its_outputs(monkeypatch) -> None:
    """VMatcher shares one ScratchBuffers among its parts; with every intermediate kept (threshold 0) the
    forward gives the plain path's matches, and copies of the model start without kept buffers."""
    import copy

    from vmatcher_hloc.model import common
    from vmatcher_hloc.model.common import ScratchBuffers

    torch.manual_seed(0)
    matcher = load_model("T", weights="random", device="cpu", precision="fp32", opt=True,
                         thr=-1e4)
    holders = [m for m in matcher.net.modules() if isinstance(getattr(m, "scratch", None), ScratchBuffers)]
    assert len({id(m.scratch) for m in holders}) == 1 and len(holders) >= 3 + len(matcher.net.vim_layers) // 2
    image0, image1 = torch.rand(1, 1, 96, 128), torch.rand(1, 1, 96, 128)
    monkeypatch.setattr(common, "MMAP_THRESHOLD_BYTES", 10 ** 12)
    plain = matcher.forward(image0, image1, return_conf_matrix=False)
    monkeypatch.setattr(common, "MMAP_THRESHOLD_BYTES", 0)
    kept = matcher.forward(image0, image1, return_conf_matrix=False)
    assert {name for _, name in holders[0].scratch._store} == {"a", "b"}
    assert len(plain["mkpts0_f"]) > 20
    for key in ("mkpts0_f", "mkpts1_f", "mconf"):
        torch.testing.assert_close(kept[key], plain[key], rtol=1e-4, atol=1e-3)
    copied = copy.deepcopy(matcher.net)
    assert copied.backbone.scratch._store == {} and copied.backbone.scratch is copied.fine_preprocess.scratch

"""Parity with the reference VMatcher forward (fixtures from the official code: T in tests/fixtures, B and
T-Bi in the shared data folder).

Tolerances are the ones suggested by the fixture README (about 10x above what an independent
re-implementation reached); match ids and stage-1 indices must be exactly equal.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import pytest
import torch

from vmatcher_hloc import load_model
from vmatcher_hloc.checkpoint import load_weights, read_state_dict
from vmatcher_hloc.config import get_config
from vmatcher_hloc.model import VMatcher

from tests.helpers import FIXTURES, shared_path

VARIANTS = {"T": "vmatcher-t", "TBi": "vmatcher-t-bi", "B": "vmatcher-b"}
CASES = [(c, m) for c in ("same", "diff") for m in ("full", "opt")]


def fixture_dir(variant: str) -> Path:
    if variant == "T":
        return FIXTURES / "parity_T"
    return shared_path("fixtures", "parity")


@lru_cache(maxsize=None)
def load_fixture(variant: str):
    root = fixture_dir(variant)
    config = json.loads((root / f"config_{variant}.json").read_text())
    inputs = torch.load(root / "inputs.pt", weights_only=True)
    expected = torch.load(root / f"expected_{variant}.pt", weights_only=True)
    state = read_state_dict(root / f"vmatcher_{variant}_random.ckpt")
    return config, inputs, expected, state


def run_settings(config: dict, case: str, mode: str) -> dict:
    run = config["runs"][f"{case}/{mode}"]
    return {k: run[k] for k in ("thr", "border_rm", "skip_softmax", "fp16matmul")}


def build(variant: str, case: str, mode: str) -> VMatcher:
    config, _, _, state = load_fixture(variant)
    net = VMatcher(get_config(VARIANTS[variant], **run_settings(config, case, mode)))
    load_weights(net, state, f"fixture {variant}")
    return net.eval()


def expected_conf(expected: dict, case: str, mode: str) -> torch.Tensor:
    key = f"{case}/{mode}/conf_matrix"
    if key in expected:
        return expected[key]
    logits = expected[f"{case}/opt/conf_matrix"]  # full conf of TBi/B: dual softmax of the stored logits
    return logits.softmax(1) * logits.softmax(2)


def check_outputs(out: dict, expected: dict, case: str, mode: str, conf: bool = True) -> None:
    exp = {k.split("/")[-1]: v for k, v in expected.items() if k.startswith(f"{case}/{mode}/")}
    for key in ("b_ids", "i_ids", "j_ids", "idx_l", "idx_r"):
        assert torch.equal(out[key], exp[key]), f"{key} differs"
    if conf:
        atol = 1e-4 if mode == "opt" else 1e-6
        torch.testing.assert_close(out["conf_matrix"], expected_conf(expected, case, mode), atol=atol, rtol=0)
    torch.testing.assert_close(out["mconf"], exp["mconf"], atol=1e-4 if mode == "opt" else 1e-8, rtol=0)
    for key in ("mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f"):
        torch.testing.assert_close(out[key], exp[key], atol=1e-3, rtol=0)


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("case,mode", CASES)
def test_reference_outputs(variant: str, case: str, mode: str) -> None:
    _, inputs, expected, _ = load_fixture(variant)
    net = build(variant, case, mode)
    with torch.no_grad():
        out = net(inputs[f"{case}/image0"], inputs[f"{case}/image1"])
    check_outputs(out, expected, case, mode)


def test_intermediates_T() -> None:
    """Backbone taps, norm_i, every block output, norm_f and the fine windows (T, same/full)."""
    _, inputs, expected, _ = load_fixture("T")
    exp = {k[len("same/full/"):]: v for k, v in expected.items() if k.startswith("same/full/")}
    net = build("T", "same", "full")
    seen: dict[str, torch.Tensor] = {}

    def keep(name):
        def hook(module, args, output):
            seen[name] = output
        return hook

    net.backbone.register_forward_hook(keep("backbone"))
    net.norm_i.register_forward_hook(keep("norm_i"))
    for i, block in enumerate(net.vim_layers):
        block.register_forward_hook(keep(f"block{i}"))
    net.fine_preprocess.register_forward_hook(keep("fine"))
    with torch.no_grad():  # the fine matrices: the path that builds every window at once (the hook sees them)
        out = net(inputs["same/image0"], inputs["same/image1"], return_fine_matrices=True)
    check_outputs(out, expected, "same", "full")

    feats = seen["backbone"]  # same-size images run as one batch of two
    for tap in ("feats_c", "feats_x2", "feats_x1"):
        chan = exp[f"{tap}_chan"]
        for i in (0, 1):  # 3e-5: oneDNN's AVX2 kernels sum in another order than its AVX-512 ones (2.6e-5 seen)
            torch.testing.assert_close(feats[tap][i:i + 1, chan], exp[f"{tap}_{i}"], atol=3e-5, rtol=0)
    chan = exp["token_chan"]
    for i in (0, 1):
        torch.testing.assert_close(seen["norm_i"][i:i + 1][..., chan], exp[f"norm_i_{i}"], atol=3e-5, rtol=0)
    for b in range(len(net.vim_layers)):
        for i in (0, 1):
            torch.testing.assert_close(seen[f"block{b}"][i][..., chan], exp[f"vim_layers.{b}.feat_c{i}"],
                                       atol=3e-5, rtol=0)
    win0, win1 = seen["fine"]
    sel = exp["fine_sel"]
    torch.testing.assert_close(win0[sel], exp["feat_f0_unfold"], atol=3e-4, rtol=0)
    torch.testing.assert_close(win1[sel], exp["feat_f1_unfold"], atol=3e-4, rtol=0)


@pytest.mark.parametrize("case,mode", CASES)
def test_public_api_fused_T(case: str, mode: str) -> None:
    """load_model (official-format file, BN fused, fp32) reproduces the reference matches."""
    config, inputs, expected, _ = load_fixture("T")
    matcher = load_model("vmatcher-t", weights=FIXTURES / "parity_T" / "vmatcher_T_random.ckpt",
                         precision="fp32", device="cpu", **run_settings(config, case, mode))
    assert matcher.net.backbone.block_1.layer.__class__.__name__ == "Conv2d"  # fused
    pred = matcher.match_tensors(inputs[f"{case}/image0"], inputs[f"{case}/image1"])
    torch.testing.assert_close(pred["keypoints0"], expected[f"{case}/{mode}/mkpts0_f"], atol=1e-3, rtol=0)
    torch.testing.assert_close(pred["keypoints1"], expected[f"{case}/{mode}/mkpts1_f"], atol=1e-3, rtol=0)
    raw = pred["logits"] if mode == "opt" else pred["scores"]  # Opt: scores are sigmoid(logit - thr)
    torch.testing.assert_close(raw, expected[f"{case}/{mode}/mconf"], atol=1e-4 if mode == "opt" else 1e-8, rtol=0)


def test_bf16_logits_close_to_fp32() -> None:
    """bf16 autocast keeps norms/softmax/scan in fp32: coarse logits stay close to the fp32 reference."""
    config, inputs, expected, _ = load_fixture("T")
    settings = run_settings(config, "same", "opt")
    settings["fp16matmul"] = False  # similarity in fp32: isolates the error of the bf16 network body
    matcher = load_model("vmatcher-t", weights=FIXTURES / "parity_T" / "vmatcher_T_random.ckpt",
                         precision="bf16", device="cpu", **settings)
    out = matcher.forward(inputs["same/image0"], inputs["same/image1"])
    diff = (out["conf_matrix"] - expected["same/opt/conf_matrix"]).abs()
    assert out["conf_matrix"].dtype == torch.float32
    assert diff.mean() < 0.05 and diff.max() < 0.5, (diff.mean(), diff.max())

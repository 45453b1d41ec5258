"""The soft-argmax sub-pixel option: exact expectations of known logits, the same offsets in the training and
inference paths, a loss that is zero at the truth, and weights that carry their refinement mode."""

import math

import pytest
import torch

from vmatcher_hloc.api import load_model
from vmatcher_hloc.checkpoint import save_state_dict
from vmatcher_hloc.config import FineMatchingConfig, get_config
from vmatcher_hloc.model import VMatcher
from vmatcher_hloc.model.fine import FineMatching, window_softargmax
from vmatcher_hloc.train.losses import LossConfig, subpixel_loss, total_loss


def _logits(right: float, down: float, r: int = 4, c: int = 5, temperature: float = 10.0) -> torch.Tensor:
    """Logits whose softmax at ``temperature`` weighs (r, c) 1, (r, c + 1) ``right``, (r + 1, c) ``down``
    and every other cell ~0."""
    g = torch.full((10, 10), -1e4)
    g[r, c], g[r, c + 1], g[r + 1, c] = 0.0, temperature * math.log(right), temperature * math.log(down)
    return g


def test_softargmax_is_centred_on_the_match() -> None:
    """Weights 1 : 1 : 1 (centre, right, below) -> expectation (1/3, 1/3); the window is centred (no quirk)."""
    out = window_softargmax(_logits(1.0, 1.0)[None], torch.tensor([4]), torch.tensor([5]))
    torch.testing.assert_close(out, torch.tensor([[1 / 3, 1 / 3]]), atol=1e-6, rtol=0)
    out = window_softargmax(_logits(3.0, 1e-20)[None], torch.tensor([4]), torch.tensor([5]))
    torch.testing.assert_close(out, torch.tensor([[0.75, 0.0]]), atol=1e-6, rtol=0)
    peak = torch.full((1, 10, 10), -1e4)
    peak[0, 4, 5] = 0.0
    assert window_softargmax(peak, torch.tensor([4]), torch.tensor([5])).abs().max() < 1e-12
    # the temperature divides the logits: a gap of 10 ln 2 weighs 1 : 1/2 at 10, 1 : 1/1024 at 1
    g = torch.full((1, 10, 10), -1e4)
    g[0, 4, 5], g[0, 4, 6] = 0.0, -10 * math.log(2)
    at10 = window_softargmax(g, torch.tensor([4]), torch.tensor([5]))
    at1 = window_softargmax(g, torch.tensor([4]), torch.tensor([5]), temperature=1.0)
    assert float(at10[0, 0]) == pytest.approx(1 / 3, abs=1e-6) and float(at1[0, 0]) == pytest.approx(1 / 1025, abs=1e-6)


def test_unknown_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="subpixel"):
        FineMatching(FineMatchingConfig(subpixel="cubic"))


def test_softargmax_mode_same_in_both_paths_and_equal_to_the_window_expectation() -> None:
    """The blockwise inference path and the full-matrix path give the same keypoints, and mkpts1_f is the
    stage-1 keypoint plus the soft-argmax of row idx_l of the stage-1 logits around idx_r."""
    torch.manual_seed(0)
    fm = FineMatching(FineMatchingConfig(subpixel="softargmax"), block=3)
    win0, win1 = 4 * torch.randn(7, 64, 64), 4 * torch.randn(7, 100, 64)  # logits of a few units
    k0, k1 = torch.rand(7, 2) * 100, torch.rand(7, 2) * 100
    full = fm(win0, win1, k0, k1, return_matrices=True)
    fast = fm(win0, win1, k0, k1, return_matrices=False)
    torch.testing.assert_close(fast["mkpts1_f"], full["mkpts1_f"])
    il, ir = full["idx_l"][:, 0], full["idx_r"][:, 0]
    sim = fm.similarities(win0, win1)["sim_matrix_f"][torch.arange(7), il].reshape(7, 10, 10)
    off = window_softargmax(sim, ir // 8 + 1, ir % 8 + 1)
    torch.testing.assert_close(full["mkpts1_f"] - full["mkpts1_c"], off)
    assert float(off.abs().max()) > 0.01  # random features: the refinement moves the points
    ref = FineMatching(FineMatchingConfig())(win0, win1, k0, k1, return_matrices=True)
    torch.testing.assert_close(ref["mkpts1_c"], full["mkpts1_c"])  # stage 1 is untouched
    assert not torch.allclose(ref["mkpts1_f"], full["mkpts1_f"])


def _fspv(gt: torch.Tensor) -> dict:
    return {"f_m_ids": torch.tensor([0]), "f_i_ids": torch.tensor([3]), "f_j_ids": torch.tensor([3 * 8 + 4]),
            "f_j_di": torch.tensor([3]), "f_j_dj": torch.tensor([4]), "f_weight": torch.ones(1), "expec_f_gt": gt}


def test_subpixel_loss_zero_at_the_truth_larger_elsewhere() -> None:
    sim = torch.full((1, 64, 100), -1e4)
    sim[0, 3] = _logits(1.0, 1.0).flatten()  # GT pixel (3, 4) of the central crop = padded (4, 5)
    cfg = LossConfig(subpixel_weight=1.0)
    assert float(subpixel_loss(sim, _fspv(torch.tensor([[1 / 3, 1 / 3]])), cfg)) < 1e-12
    wrong = float(subpixel_loss(sim, _fspv(torch.tensor([[-1 / 6, 1 / 3]])), cfg))
    assert wrong == pytest.approx(0.25, abs=1e-6)


def test_subpixel_loss_trains_the_logits() -> None:
    """Gradient steps on the logits alone move the soft-argmax onto the ground truth."""
    sim = torch.zeros(1, 64, 100, requires_grad=True)
    fspv = _fspv(torch.tensor([[0.3, -0.2]]))
    opt = torch.optim.SGD([sim], lr=200.0)  # the temperature (10) scales the gradients down
    first = None
    for _ in range(200):
        opt.zero_grad()
        loss = subpixel_loss(sim, fspv)
        first = float(loss.detach()) if first is None else first
        loss.backward()
        opt.step()
    assert first > 0.1 and float(loss.detach()) < 1e-4


def test_total_loss_adds_the_subpixel_term_only_when_weighted() -> None:
    fspv = _fspv(torch.tensor([[0.2, 0.2]]))
    spv = {"spv_b_ids": torch.tensor([0]), "spv_i_ids": torch.tensor([1]), "spv_j_ids": torch.tensor([1]),
           "spv_weight": torch.ones(1)}
    sim = torch.full((1, 64, 100), -1e4)
    sim[0, 3] = _logits(1e-20, 1e-20).flatten()  # soft-argmax (0, 0)
    out = {"conf_matrix": torch.full((1, 4, 4), 0.25), "conf_matrix_f": torch.full((1, 64, 64), 1 / 64),
           "sim_matrix_ff": torch.zeros(1, 64, 100), "sim_matrix_f": sim}
    base, sc = total_loss(out, spv, fspv, LossConfig())
    assert "loss_s" not in sc
    loss, ss = total_loss(out, spv, fspv, LossConfig(subpixel_weight=2.0))
    assert ss["loss_s"] == pytest.approx(0.08, abs=1e-5)
    assert float(loss) == pytest.approx(float(base) + 2.0 * 0.08, abs=1e-5)


def test_weights_carry_their_subpixel_mode(tmp_path) -> None:
    net = VMatcher(get_config("vmatcher-t"))
    soft = save_state_dict(net, tmp_path / "soft.pt", meta={"subpixel": "softargmax"})
    plain = save_state_dict(net, tmp_path / "plain.pt")
    assert load_model("vmatcher-t", weights=soft, device="cpu").net.config.fine.subpixel == "softargmax"
    assert load_model("vmatcher-t", weights=plain, device="cpu").net.config.fine.subpixel == "reference"
    forced = load_model("vmatcher-t", weights=soft, device="cpu", subpixel="reference")
    assert forced.net.config.fine.subpixel == "reference"


def test_unknown_mode_in_weights_names_the_file(tmp_path) -> None:
    from vmatcher_hloc.errors import CheckpointError

    bad = save_state_dict(VMatcher(get_config("vmatcher-t")), tmp_path / "bad.pt", meta={"subpixel": "cubic"})
    with pytest.raises(CheckpointError, match=r"bad\.pt.*cubic"):
        load_model("vmatcher-t", weights=bad, device="cpu")


def test_hloc_conf_selects_the_subpixel_mode(tmp_path) -> None:
    from vmatcher_hloc.matching.dense import VMatcherDense

    path = save_state_dict(VMatcher(get_config("vmatcher-t")), tmp_path / "soft.pt", meta={"subpixel": "softargmax"})
    conf = {"name": "vmatcher", "variant": "T", "weights": str(path), "device": "cpu"}
    assert VMatcherDense(conf).net.config.fine.subpixel == "softargmax"
    assert VMatcherDense({**conf, "subpixel": "reference"}).net.config.fine.subpixel == "reference"


def test_cli_flag_overrides_the_weights_mode(tmp_path) -> None:
    import argparse

    from vmatcher_hloc.cli import model_from_args

    path = save_state_dict(VMatcher(get_config("vmatcher-t")), tmp_path / "soft.pt", meta={"subpixel": "softargmax"})
    args = argparse.Namespace(variant="T", weights=str(path), device="cpu", precision="fp32", opt=False,
                              subpixel=None)
    assert model_from_args(args).net.config.fine.subpixel == "softargmax"
    args.subpixel = "reference"
    matcher = model_from_args(args)
    assert matcher.net.config.fine.subpixel == "reference" and "subpixel=reference" in repr(matcher)

"""Losses: ~zero for a perfect prediction, larger for a wrong one; stage-2 indexing equals inference."""

import torch

from vmatcher_hloc.config import FineMatchingConfig
from vmatcher_hloc.model.fine import FineMatching
from vmatcher_hloc.train.losses import (LossConfig, coarse_loss, fine_loss, focal_positive, local_loss,
                                        stage2_expectation, total_loss)


def _coarse_case():
    spv = {"spv_b_ids": torch.tensor([0, 0, 1]), "spv_i_ids": torch.tensor([1, 2, 3]),
           "spv_j_ids": torch.tensor([2, 0, 3]), "spv_weight": torch.ones(3)}
    perfect = torch.zeros(2, 4, 4)
    perfect[spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"]] = 1.0
    return spv, perfect


def test_focal_values():
    assert focal_positive(torch.tensor(1.0)) < 1e-12
    p = torch.tensor(0.5)
    assert torch.isclose(focal_positive(p), -0.25 * 0.25 * torch.log(p))


def test_coarse_loss_perfect_vs_wrong():
    spv, perfect = _coarse_case()
    assert coarse_loss(perfect, spv) < 1e-10
    uniform = torch.full((2, 4, 4), 1 / 16)
    assert coarse_loss(uniform, spv) > 0.1
    half = spv | {"spv_weight": torch.full((3,), 0.5)}
    assert torch.isclose(coarse_loss(uniform, half), coarse_loss(uniform, spv) * 0.5)
    empty = {k: v[:0] for k, v in spv.items()}
    conf = uniform.clone().requires_grad_()
    loss = coarse_loss(conf, empty)
    loss.backward()  # no ground truth: zero loss, graph intact
    assert loss == 0 and conf.grad is not None


def _fine_case(m=3):
    fspv = {"f_m_ids": torch.arange(m), "f_i_ids": torch.tensor([0, 9, 63])[:m],
            "f_j_ids": torch.tensor([9, 18, 0])[:m], "f_weight": torch.ones(m)}
    fspv["f_j_di"], fspv["f_j_dj"] = fspv["f_j_ids"] // 8, fspv["f_j_ids"] % 8
    return fspv


def test_fine_loss_perfect_vs_wrong():
    fspv = _fine_case()
    perfect = torch.zeros(3, 64, 64)
    perfect[fspv["f_m_ids"], fspv["f_i_ids"], fspv["f_j_ids"]] = 1
    assert fine_loss(perfect, fspv) < 1e-10
    wrong = torch.zeros(3, 64, 64)
    wrong[fspv["f_m_ids"], fspv["f_i_ids"], (fspv["f_j_ids"] + 1) % 64] = 1
    assert fine_loss(wrong, fspv) > 3.0


def test_stage2_indexing_matches_inference():
    """The loss gathers the 3x3 window exactly as FineMatching does at inference (quirk included)."""
    torch.manual_seed(0)
    sim_ff = torch.randn(5, 64, 100)
    idx_l = torch.tensor([0, 5, 63, 17, 40])
    idx_r = torch.tensor([0, 7, 63, 8, 36])  # rows/cols 0 exercise the -1 wrap-around
    expected = FineMatching(FineMatchingConfig()).local_expectation(sim_ff, idx_l, idx_r)
    got = stage2_expectation(sim_ff, torch.arange(5), idx_l, idx_r // 8, idx_r % 8)
    assert torch.allclose(got, expected, atol=1e-6)


def test_stage2_window_is_up_left_of_the_match():
    """A peak at padded (r, c) = central (r - 1, c - 1) is the window centre for GT pixel (r, c)."""
    sim_ff = torch.zeros(1, 64, 100)
    grid = sim_ff.view(1, 64, 10, 10)
    grid[0, 3, 4, 5] = 50.0  # padded row 4, col 5
    e = stage2_expectation(sim_ff, torch.tensor([0]), torch.tensor([3]), torch.tensor([4]), torch.tensor([5]))
    assert torch.allclose(e, torch.zeros(1, 2), atol=1e-3)  # centred: (di, dj) index the padded grid directly
    e = stage2_expectation(sim_ff, torch.tensor([0]), torch.tensor([3]), torch.tensor([4]), torch.tensor([4]))
    assert e[0, 0] > 0.9 and abs(e[0, 1]) < 1e-3  # peak one column to the right


def test_local_loss_perfect_vs_wrong():
    fspv = _fine_case(1) | {"expec_f_gt": torch.tensor([[0.4, -0.3]])}
    di, dj = int(fspv["f_j_di"][0]), int(fspv["f_j_dj"][0])
    good = torch.zeros(1, 64, 100)
    m_i = int(fspv["f_i_ids"][0])
    bad = good.clone()
    bad.view(1, 64, 10, 10)[0, m_i, di + 1, dj + 1] = 60.0  # pulls the estimate to (+1, +1)
    cfg = LossConfig()
    # soft-argmax of ``good`` (uniform) is (0, 0): loss = |gt|^2
    assert torch.isclose(local_loss(good, fspv, cfg), torch.tensor(0.4 ** 2 + 0.3 ** 2), atol=1e-6)
    assert local_loss(bad, fspv, cfg) > 1.0
    zero_gt = fspv | {"expec_f_gt": torch.zeros(1, 2)}
    assert local_loss(good, zero_gt, cfg) < 1e-12


def test_total_loss_weights():
    spv, perfect = _coarse_case()
    fspv = _fine_case() | {"expec_f_gt": torch.zeros(3, 2)}
    out = {"conf_matrix": torch.full((2, 4, 4), 1 / 16), "conf_matrix_f": torch.full((3, 64, 64), 1 / 64),
           "sim_matrix_ff": torch.zeros(3, 64, 100)}
    loss, sc = total_loss(out, spv, fspv)
    assert abs(sc["loss"] - (sc["loss_c"] + sc["loss_f"] + 0.25 * sc["loss_l"])) < 1e-6
    out_perfect = dict(out, conf_matrix=perfect)
    fperfect = torch.zeros(3, 64, 64)
    fperfect[fspv["f_m_ids"], fspv["f_i_ids"], fspv["f_j_ids"]] = 1
    out_perfect["conf_matrix_f"] = fperfect
    assert total_loss(out_perfect, spv, fspv)[0] < 1e-8 < loss

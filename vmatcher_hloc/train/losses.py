"""Training loss of the reference (ELoFTR / VMatcher): L = w_c * L_c + w_f * L_f1 + w_l * L_f2.

- L_c: focal loss (alpha 0.25, gamma 2) on the coarse dual-softmax probabilities at ground-truth matches
  only (sparse supervision), times the overlap weight (and the padding weight if any), mean over matches.
- L_f1: the same focal loss on the pixel-level matrix ``conf_matrix_f`` (M, 64, 64) at ground-truth pixels.
- L_f2: squared L2 between the 3x3 soft-argmax of ``sim_matrix_ff`` and the sub-pixel ground truth.

Not in the reference, off by default (``subpixel_weight = 0``): L_s, squared L2 between the 3x3 soft-argmax
of the stage-1 logits centred on each ground-truth pixel (``FineMatchingConfig.subpixel = "softargmax"``)
and the sub-pixel ground truth. It trains no extra parameter, so the weights stay interchangeable.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..model.fine import window_softargmax


@dataclass
class LossConfig:
    coarse_weight: float = 1.0
    fine_weight: float = 1.0
    local_weight: float = 0.25
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    fine_correct_thr: float = 1.0
    local_regress_temperature: float = 10.0
    window: int = 8
    subpixel_weight: float = 0.0  # L_s (not in the reference); needs ``sim_matrix_f`` in the outputs


def focal_positive(p: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """-alpha (1 - p)^gamma log p, with p clamped to [1e-6, 1 - 1e-6] (reference)."""
    p = p.clamp(1e-6, 1 - 1e-6)
    return -alpha * (1 - p).pow(gamma) * p.log()


def coarse_loss(conf_matrix: torch.Tensor, spv: dict, cfg: LossConfig = LossConfig(),
                mask0: torch.Tensor | None = None, mask1: torch.Tensor | None = None) -> torch.Tensor:
    b, i, j = spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"]
    if len(b) == 0:  # no ground truth: a zero loss that keeps the graph (reference: dummy with weight 0)
        return conf_matrix.float().sum() * 0.0
    loss = focal_positive(conf_matrix[b, i, j].float(), cfg.focal_alpha, cfg.focal_gamma)
    loss = loss * spv["spv_weight"]
    if mask0 is not None:
        loss = loss * (mask0.reshape(len(mask0), -1)[b, i] * mask1.reshape(len(mask1), -1)[b, j]).float()
    return loss.mean()


def fine_loss(conf_matrix_f: torch.Tensor, fspv: dict, cfg: LossConfig = LossConfig()) -> torch.Tensor:
    m, i, j = fspv["f_m_ids"], fspv["f_i_ids"], fspv["f_j_ids"]
    if len(m) == 0:
        return conf_matrix_f.float().sum() * 0.0
    loss = focal_positive(conf_matrix_f[m, i, j].float(), cfg.focal_alpha, cfg.focal_gamma)
    return (loss * fspv["f_weight"]).mean()


def stage2_expectation(sim_matrix_ff: torch.Tensor, m_ids: torch.Tensor, i_ids: torch.Tensor,
                       di: torch.Tensor, dj: torch.Tensor, window: int = 8,
                       temperature: float = 10.0) -> torch.Tensor:
    """Soft-argmax (x, y) in {-1, 0, 1} units over the 3x3 neighbourhood of (di, dj) -> (P, 2).

    ``sim_matrix_ff`` (M, W*W, (W+2)^2) is indexed as a (W+2) x (W+2) grid with the *central-crop*
    indices (di, dj) directly, i.e. without the +1 offset, and index -1 wraps to the last row/column:
    the reference's stage-2 indexing at inference, which its loss shares.
    """
    grid = sim_matrix_ff.reshape(-1, window * window, window + 2, window + 2)[m_ids, i_ids]
    return window_softargmax(grid, di, dj, temperature)


def local_loss(sim_matrix_ff: torch.Tensor, fspv: dict, cfg: LossConfig = LossConfig()) -> torch.Tensor:
    gt = fspv["expec_f_gt"]
    correct = gt.abs().amax(-1) < cfg.fine_correct_thr if len(gt) else gt.new_zeros(0, dtype=torch.bool)
    if not bool(correct.any()):
        return sim_matrix_ff.float().sum() * 0.0
    sel = {k: fspv[k][correct] for k in ("f_m_ids", "f_i_ids", "f_j_di", "f_j_dj")}
    expec = stage2_expectation(sim_matrix_ff, sel["f_m_ids"], sel["f_i_ids"], sel["f_j_di"], sel["f_j_dj"],
                               cfg.window, cfg.local_regress_temperature)
    return ((expec - gt[correct]) ** 2).sum(-1).mean()


def subpixel_loss(sim_matrix_f: torch.Tensor, fspv: dict, cfg: LossConfig = LossConfig()) -> torch.Tensor:
    """L_s: the soft-argmax of the stage-1 logits ``sim_matrix_f`` (M, W*W, (W+2)^2) over the 3x3 centred on
    each ground-truth pixel vs its sub-pixel ground truth, mean squared L2 over the ground-truth pixels."""
    m, i = fspv["f_m_ids"], fspv["f_i_ids"]
    if len(m) == 0:
        return sim_matrix_f.float().sum() * 0.0
    w = cfg.window
    grid = sim_matrix_f[m, i].reshape(-1, w + 2, w + 2)
    expec = window_softargmax(grid, fspv["f_j_di"] + 1, fspv["f_j_dj"] + 1, cfg.local_regress_temperature)
    return ((expec - fspv["expec_f_gt"].float()) ** 2).sum(-1).mean()


def total_loss(out: dict, spv: dict, fspv: dict, cfg: LossConfig = LossConfig(),
               mask0: torch.Tensor | None = None,
               mask1: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """``out`` holds ``conf_matrix``, ``conf_matrix_f``, ``sim_matrix_ff``; returns (loss, scalars)."""
    lc = coarse_loss(out["conf_matrix"], spv, cfg, mask0, mask1)
    lf = fine_loss(out["conf_matrix_f"], fspv, cfg)
    ll = local_loss(out["sim_matrix_ff"], fspv, cfg)
    loss = cfg.coarse_weight * lc + cfg.fine_weight * lf + cfg.local_weight * ll
    scalars = {"loss_c": float(lc.detach()), "loss_f": float(lf.detach()), "loss_l": float(ll.detach())}
    if cfg.subpixel_weight:
        ls = subpixel_loss(out["sim_matrix_f"], fspv, cfg)
        loss = loss + cfg.subpixel_weight * ls
        scalars["loss_s"] = float(ls.detach())
    return loss, {"loss": float(loss.detach()), **scalars}

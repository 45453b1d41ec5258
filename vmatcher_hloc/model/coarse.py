"""Coarse matching (spec §5.9, identical to ELoFTR): dual-softmax or logits, threshold, border, mutual NN."""

from __future__ import annotations

from contextlib import nullcontext

import torch
from torch import nn

from ..config import CoarseMatchingConfig
from .common import GridSize


def border_mask(hw: GridSize, border: int, device: torch.device) -> torch.Tensor:
    """(H*W,) bool, False for cells in the first/last ``border`` rows or columns of the grid."""
    rows = torch.arange(hw[0], device=device)
    cols = torch.arange(hw[1], device=device)
    if border <= 0:
        return torch.ones(hw[0] * hw[1], dtype=torch.bool, device=device)
    keep_r = (rows >= border) & (rows < hw[0] - border)
    keep_c = (cols >= border) & (cols < hw[1] - border)
    return (keep_r[:, None] & keep_c[None, :]).flatten()


def cell_coordinates(ids: torch.Tensor, hw: GridSize, scale: float | torch.Tensor) -> torch.Tensor:
    """Token index -> (x, y) = 8 x cell index (the cell's top-left pixel, not its centre), times scale."""
    return torch.stack([ids % hw[1], torch.div(ids, hw[1], rounding_mode="floor")], dim=1) * scale


class CoarseMatching(nn.Module):
    """No parameters. ``forward`` returns the match ids, confidences and coarse keypoints."""

    def __init__(self, cfg: CoarseMatchingConfig):
        super().__init__()
        self.cfg = cfg

    def similarity(self, feat0: torch.Tensor, feat1: torch.Tensor) -> torch.Tensor:
        """(N, L, C), (N, S, C) -> conf_matrix (N, L, S): dual softmax, or logits in Opt mode."""
        cfg = self.cfg
        feat0, feat1 = feat0 / feat0.shape[-1] ** 0.5, feat1 / feat1.shape[-1] ** 0.5
        # fp16matmul: similarity under the ambient autocast; otherwise autocast disabled (fp32 math)
        context = nullcontext() if cfg.fp16matmul else torch.autocast(feat0.device.type, enabled=False)
        with context:
            if not cfg.fp16matmul:
                feat0, feat1 = feat0.float(), feat1.float()
            sim = torch.einsum("nlc,nsc->nls", feat0, feat1) / cfg.dsmax_temperature
        sim = sim.float()
        if cfg.skip_softmax:
            return sim
        return sim.softmax(1) * sim.softmax(2)

    def select(self, conf: torch.Tensor, hw0: GridSize, hw1: GridSize) -> dict[str, torch.Tensor]:
        """Threshold, border removal and mutual nearest neighbours -> b_ids, i_ids, j_ids, mconf."""
        cfg = self.cfg
        mask = conf > cfg.thr
        valid = border_mask(hw0, cfg.border_rm, conf.device)[:, None] & border_mask(hw1, cfg.border_rm, conf.device)
        mask &= valid
        mask &= conf == conf.max(dim=2, keepdim=True).values
        mask &= conf == conf.max(dim=1, keepdim=True).values
        mask_v, all_j_ids = mask.max(dim=2)
        b_ids, i_ids = torch.where(mask_v)
        j_ids = all_j_ids[b_ids, i_ids]
        return {"b_ids": b_ids, "i_ids": i_ids, "j_ids": j_ids, "mconf": conf[b_ids, i_ids, j_ids]}

    def forward(self, feat0: torch.Tensor, feat1: torch.Tensor, hw0_i: GridSize, hw0_c: GridSize,
                hw1_c: GridSize, scale0: torch.Tensor | None = None,
                scale1: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        conf = self.similarity(feat0, feat1)
        out = self.select(conf, hw0_c, hw1_c)
        stride = hw0_i[0] / hw0_c[0]  # taken from image 0, used for both images (upstream)
        b = out["b_ids"]
        s0 = stride * scale0[b] if scale0 is not None else stride
        s1 = stride * scale1[b] if scale1 is not None else stride
        out.update(conf_matrix=conf, m_bids=b[out["mconf"] != 0],
                   mkpts0_c=cell_coordinates(out["i_ids"], hw0_c, s0),
                   mkpts1_c=cell_coordinates(out["j_ids"], hw1_c, s1))
        return out

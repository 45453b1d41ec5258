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

    def __init__(self, cfg: CoarseMatchingConfig, chunk_rows: int = 256):
        super().__init__()
        self.cfg = cfg
        self.chunk_rows = chunk_rows  # rows of the similarity per block in select_chunked (~L2-sized)

    def logits(self, feat0: torch.Tensor, feat1: torch.Tensor) -> torch.Tensor:
        """(N, L, C), (N, S, C) -> sim = (f0/16)(f1/16)^T / temperature (N, L, S), fp32 values.

        ``fp16matmul``: the product runs under the ambient autocast (its rounding is kept); otherwise in fp32.
        """
        cfg = self.cfg
        feat0, feat1 = feat0 / feat0.shape[-1] ** 0.5, feat1 / feat1.shape[-1] ** 0.5
        context = nullcontext() if cfg.fp16matmul else torch.autocast(feat0.device.type, enabled=False)
        with context:
            if not cfg.fp16matmul:
                feat0, feat1 = feat0.float(), feat1.float()
            sim = torch.einsum("nlc,nsc->nls", feat0, feat1) / cfg.dsmax_temperature
        return sim.float()

    def similarity(self, feat0: torch.Tensor, feat1: torch.Tensor) -> torch.Tensor:
        """(N, L, C), (N, S, C) -> conf_matrix (N, L, S): dual softmax, or logits in Opt mode."""
        sim = self.logits(feat0, feat1)
        if self.cfg.skip_softmax:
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

    def select_chunked(self, feat0: torch.Tensor, feat1: torch.Tensor, hw0: GridSize,
                       hw1: GridSize) -> dict[str, torch.Tensor]:
        """:meth:`select` (:meth:`similarity`) without the (N, L, S) matrix: blocks of ``chunk_rows`` rows.

        Opt mode gives exactly the ids and ``mconf`` of the full path (same logits, same tie rules). Full
        mode ranks log conf = 2 sim - lse_L - lse_S (monotonic in conf) after a first pass for the two
        log-normalisers; it equals the full path except where conf values tie only after rounding.
        """
        n, length, _ = feat0.shape
        valid0 = border_mask(hw0, self.cfg.border_rm, feat0.device)
        valid1 = border_mask(hw1, self.cfg.border_rm, feat0.device)
        out: dict[str, list[torch.Tensor]] = {"b_ids": [], "i_ids": [], "j_ids": [], "mconf": []}
        for b in range(n):
            f0, f1 = feat0[b:b + 1], feat1[b:b + 1]
            norm = None if self.cfg.skip_softmax else self._log_normalisers(f0, f1)
            col_max = feat0.new_full((f1.shape[1],), -torch.inf, dtype=torch.float32)
            cand_i, cand_j, cand_score, cand_conf = [], [], [], []
            for start in range(0, length, self.chunk_rows):
                rows = slice(start, start + self.chunk_rows)
                sim = self.logits(f0[:, rows], f1)[0]
                score = sim if norm is None else 2 * sim - norm[0][rows, None] - norm[1]  # log conf
                col_max = torch.maximum(col_max, score.max(0).values)
                hit = (score == score.max(1, keepdim=True).values) & valid0[rows, None] & valid1
                i, j = hit.nonzero().unbind(1)  # row-major: ties in a row come in increasing j
                cand_i.append(i + start)
                cand_j.append(j)
                cand_score.append(score[i, j])
                cand_conf.append(sim[i, j] if norm is None else
                                 (sim[i, j] - norm[0][i + start]).exp() * (sim[i, j] - norm[1][j]).exp())
            i, j, score, conf = (torch.cat(c) for c in (cand_i, cand_j, cand_score, cand_conf))
            keep = (score == col_max[j]) & (conf > self.cfg.thr)
            i, j, conf = i[keep], j[keep], conf[keep]
            first = torch.ones_like(i, dtype=torch.bool)  # the first j of each row, as ``mask.max(dim=2)``
            first[1:] = i[1:] != i[:-1]
            out["b_ids"].append(torch.full_like(i[first], b))
            for key, value in (("i_ids", i), ("j_ids", j), ("mconf", conf)):
                out[key].append(value[first])
        return {k: torch.cat(v) for k, v in out.items()}

    def _log_normalisers(self, feat0: torch.Tensor, feat1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """logsumexp of sim over S (per row, (L,)) and over L (per column, (S,)), in row blocks."""
        row_lse, col_max, col_sum = [], None, None
        for start in range(0, feat0.shape[1], self.chunk_rows):
            sim = self.logits(feat0[:, start:start + self.chunk_rows], feat1)[0]
            row_max = sim.max(1, keepdim=True).values
            row_lse.append((sim - row_max).exp().sum(1).log() + row_max[:, 0])
            block_max = sim.max(0).values
            block_sum = (sim - block_max).exp().sum(0)
            if col_max is None:
                col_max, col_sum = block_max, block_sum
            else:  # online logsumexp over the row blocks
                new_max = torch.maximum(col_max, block_max)
                col_sum = col_sum * (col_max - new_max).exp() + block_sum * (block_max - new_max).exp()
                col_max = new_max
        return torch.cat(row_lse), col_sum.log() + col_max

    def forward(self, feat0: torch.Tensor, feat1: torch.Tensor, hw0_i: GridSize, hw0_c: GridSize,
                hw1_c: GridSize, scale0: torch.Tensor | None = None, scale1: torch.Tensor | None = None,
                return_conf_matrix: bool = True) -> dict[str, torch.Tensor]:
        """Match ids, ``mconf`` and coarse keypoints; ``conf_matrix`` (N, L, S) only if ``return_conf_matrix``
        (otherwise the matrix is never built: :meth:`select_chunked`)."""
        if return_conf_matrix:
            conf = self.similarity(feat0, feat1)
            out = self.select(conf, hw0_c, hw1_c)
            out["conf_matrix"] = conf
        else:
            out = self.select_chunked(feat0, feat1, hw0_c, hw1_c)
        stride = hw0_i[0] / hw0_c[0]  # taken from image 0, used for both images (upstream)
        b = out["b_ids"]
        s0 = stride * scale0[b] if scale0 is not None else stride
        s1 = stride * scale1[b] if scale1 is not None else stride
        out.update(m_bids=b[out["mconf"] != 0],
                   mkpts0_c=cell_coordinates(out["i_ids"], hw0_c, s0),
                   mkpts1_c=cell_coordinates(out["j_ids"], hw1_c, s1))
        return out

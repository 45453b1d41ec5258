"""Coarse matching (as ELoFTR): dual-softmax or logits, threshold, border, mutual NN."""

from __future__ import annotations

import math
from contextlib import nullcontext

import torch
from torch import nn

from ..config import CoarseMatchingConfig
from . import kernels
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


# exp(x - max) is evaluated with x - max clamped here: below it exp underflows to subnormals, which torch's
# CPU exp computes many times slower (most logits of a row lie far below its maximum). The clamped terms are
# < 1.7e-38 next to the maximum's exp(0) = 1, so the sums (and logsumexps) come out the same.
EXP_FLOOR = -87.0
# the running column maximum before any block in the "coarse" kernel: finite (the kernel assumes no
# infinities), and exp(it - x) is 0 for any logit x
NO_COLUMN_MAX = -3.0e38
# full mode at thresholds from here on selects in one pass over the logits (CoarseMatching._select_full_one_pass)
ONE_PASS_MIN_THR = 0.01


def _exp_shifted(x: torch.Tensor, top: torch.Tensor) -> torch.Tensor:
    """exp(max(x - top, EXP_FLOOR)), in a new tensor."""
    return (x - top).clamp_(min=EXP_FLOOR).exp_()


def _logsumexp_rows(x: torch.Tensor) -> torch.Tensor:
    """logsumexp over dim 1 of a 2-D block (faster than torch.logsumexp on the CPU)."""
    top = x.max(1, keepdim=True).values
    return _exp_shifted(x, top).sum(1).log() + top[:, 0]


class _OnlineLogSumExp:
    """logsumexp over dim 0 of a matrix that arrives in row blocks."""

    def __init__(self) -> None:
        self.max: torch.Tensor | None = None
        self.sum: torch.Tensor | None = None

    def update(self, block: torch.Tensor) -> None:
        block_max = block.max(0).values
        block_sum = _exp_shifted(block, block_max).sum(0)
        if self.max is None:
            self.max, self.sum = block_max, block_sum
            return
        new_max = torch.maximum(self.max, block_max)
        self.sum = self.sum * (self.max - new_max).exp() + block_sum * (block_max - new_max).exp()
        self.max = new_max

    def result(self) -> torch.Tensor:
        return self.sum.log() + self.max


def _block_stats_kernel(sim: torch.Tensor, log_floor: float,
                        col_lse: _OnlineLogSumExp) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """One block of the full-mode one-pass selection by the "coarse" backend: folds its columns into
    ``col_lse`` and returns (row_lse, i, j) of its candidates (entries >= row_lse + log_floor, in (i, j)
    order), one pass per row and per column instead of torch's six; None where the backend does not apply
    (then nothing was folded)."""
    if sim.dtype != torch.float32 or not sim.is_contiguous() or kernels.applies("coarse", sim) is None:
        return None
    rows, cols = sim.shape
    threads = torch.get_num_threads()
    room = int(math.exp(-log_floor)) + 2  # at most 1 / (thr e^-0.001) entries of a row reach the floor
    row_lse = torch.empty(rows)
    cand_j = torch.empty(rows, room, dtype=torch.long)
    cand_n = torch.empty(rows, dtype=torch.long)
    if not kernels.run("coarse", "row_candidates", sim.numpy(), log_floor, row_lse.numpy(), cand_j.numpy(),
                       cand_n.numpy(), threads):
        return None
    if int(cand_n.max()) > room:  # cannot happen for a finite row; the torch path decides then
        return None
    # the kernel folds into copies: a failure leaves col_lse as it was, for torch to fold this block
    col_max = torch.full((cols,), NO_COLUMN_MAX) if col_lse.max is None else col_lse.max.clone()
    col_sum = torch.zeros(cols) if col_lse.sum is None else col_lse.sum.clone()
    if kernels.run("coarse", "column_logsumexp", sim.numpy(), col_max.numpy(), col_sum.numpy(), threads):
        col_lse.max, col_lse.sum = col_max, col_sum
    else:
        col_lse.update(sim)
    keep = torch.arange(room)[None, :] < cand_n[:, None]
    i, slot = keep.nonzero(as_tuple=True)
    return row_lse, i, cand_j[i, slot]


class CoarseMatching(nn.Module):
    """No parameters. ``forward`` returns the match ids, confidences and coarse keypoints."""

    def __init__(self, cfg: CoarseMatchingConfig, chunk_rows: int = 256, max_cached: int = 2 ** 26):
        super().__init__()
        self.cfg = cfg
        self.chunk_rows = chunk_rows  # rows of the similarity per block in select_chunked (~L2-sized)
        self.max_cached = max_cached  # select_chunked keeps its blocks up to this many entries (fp32: 256 MB)

    def logits(self, feat0: torch.Tensor, feat1: torch.Tensor) -> torch.Tensor:
        """(N, L, C), (N, S, C) -> sim = (f0/16)(f1/16)^T / temperature (N, L, S), fp32 values.

        ``fp16matmul``: the product runs under the ambient autocast (its rounding is kept); otherwise in fp32.
        """
        return self._product(self._operand(feat0), self._operand(feat1))

    def _operand(self, feat: torch.Tensor) -> torch.Tensor:
        """f / sqrt(C) in the dtype of the product (fp32, or the autocast dtype with ``fp16matmul``)."""
        feat = feat / feat.shape[-1] ** 0.5
        if not self.cfg.fp16matmul:
            return feat.float()
        device = feat.device.type
        return feat.to(torch.get_autocast_dtype(device)) if torch.is_autocast_enabled(device) else feat

    def _product(self, f0: torch.Tensor, f1: torch.Tensor, as_float: bool = True) -> torch.Tensor:
        """sim in fp32 (``as_float``), or in the product's dtype (bf16 values compare like their fp32 copies)."""
        context = nullcontext() if self.cfg.fp16matmul else torch.autocast(f0.device.type, enabled=False)
        with context:
            # bmm: einsum / matmul compute this product transposed and copy it back (slow for wide S)
            sim = torch.bmm(f0, f1.transpose(1, 2)) / self.cfg.dsmax_temperature
        return sim.float() if as_float else sim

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
        """:meth:`select` (:meth:`similarity`) without the (N, L, S) matrix, in blocks of ``chunk_rows`` rows.

        Opt mode gives exactly the ids and ``mconf`` of the full path (same logits, same tie rules). Full
        mode ranks score = (2 sim - lse_S) - lse_L = log conf; it equals the full path except where conf
        values tie only after rounding. Pass 1: column maxima (and the log-normalisers); pass 2: the
        mutual test, on the rows whose maximum is some column's maximum. Pass 1's blocks are kept for
        pass 2 when the matrix has at most ``max_cached`` entries, else recomputed (Opt mode only needs them
        for rows whose maximum is not where their first maximum lies: with bf16 logits, which take few
        distinct values, that is some rows of nearly every block).
        """
        cfg, length, rows = self.cfg, feat0.shape[1], self.chunk_rows
        full = not cfg.skip_softmax
        valid0 = border_mask(hw0, cfg.border_rm, feat0.device)
        valid1 = border_mask(hw1, cfg.border_rm, feat0.device)
        starts = range(0, length, rows)
        out: dict[str, list[torch.Tensor]] = {"b_ids": [], "i_ids": [], "j_ids": [], "mconf": []}
        for b in range(feat0.shape[0]):
            f0, f1 = self._operand(feat0[b:b + 1]), self._operand(feat1[b:b + 1])
            if full and cfg.thr >= ONE_PASS_MIN_THR:
                i, j, conf = self._select_full_one_pass(f0, f1, valid0, valid1)
                out["b_ids"].append(torch.full_like(i, b))
                for key, v in (("i_ids", i), ("j_ids", j), ("mconf", conf)):
                    out[key].append(v)
                continue
            cache = length * f1.shape[1] <= self.max_cached
            blocks, row_lse, col_lse = [], [], _OnlineLogSumExp()

            def block(k: int) -> torch.Tensor:
                """Block k of sim (Opt) or of 2 sim - lse_S (full; lse_S and lse_L are gathered on the way)."""
                sim = self._product(f0[:, starts[k]:starts[k] + rows], f1, as_float=full)[0]
                if not full:
                    return sim
                if k == len(row_lse):
                    col_lse.update(sim)
                    row_lse.append(_logsumexp_rows(sim))
                return 2 * sim - row_lse[k][:, None]

            # results of pass 1 go into buffers allocated once: small tensors allocated between the large
            # blocks fragment the heap (a higher peak memory)
            col_max = None
            row_top, row_arg = None, torch.empty(length, dtype=torch.long, device=feat0.device)
            for k, start in enumerate(starts):  # pass 1
                value = block(k)
                if col_max is None:
                    col_max = value.amax(0)
                    row_top = value.new_empty(length)
                else:
                    torch.maximum(col_max, value.amax(0), out=col_max)
                if not full:  # Opt: the row maxima (and their first positions) are final
                    torch.max(value, 1, out=(row_top[start:start + rows], row_arg[start:start + rows]))
                if cache:
                    blocks.append(value)
            col_norm = col_lse.result() if full else None
            col_best = col_max - col_norm if full else col_max  # = max_i (value_ij - lse_L_j) exactly
            # a match needs score == col_best[j]: NaN (equal to nothing) rules out border columns and,
            # in Opt mode, columns at or below the threshold (score == col_best > thr)
            keep = valid1 if full else valid1 & (col_best.float() > cfg.thr)
            col_best = torch.where(keep, col_best, torch.nan)
            for k, start in enumerate(starts):  # pass 2, on the rows whose maximum is some column's maximum
                if full:
                    value = blocks[k] if cache else block(k)
                    score = value - col_norm
                    top, arg = score.max(1)
                else:
                    top, arg = row_top[start:start + rows], row_arg[start:start + rows]
                cand = (valid0[start:start + rows] & torch.isin(top, col_best)).nonzero()[:, 0]
                if not len(cand):
                    continue
                # the first maximum of a row (torch.max's index) is the match when it is also its column's
                # maximum: select() takes the first j that is both
                direct = col_best[arg[cand]] == top[cand]
                i, j = cand[direct], arg[cand[direct]]
                ties = cand[~direct]  # tied row maxima whose first occurrence is not a column maximum
                if len(ties):
                    # Opt without the cache: recompute the whole block (same shape: the same bits; fewer
                    # rows may round differently)
                    sub = (score if full else blocks[k] if cache else block(k))[ties]
                    found, j_tie = ((sub == top[ties, None]) & (sub == col_best)).max(1)
                    hit = found.nonzero()[:, 0]
                    i, order = torch.cat([i, ties[hit]]).sort()
                    j = torch.cat([j, j_tie[hit]])[order]
                if full:  # conf = softmax over L * softmax over S at (i, j)
                    sim = (value[i, j] + row_lse[k][i]) / 2
                    conf = (sim - row_lse[k][i]).exp() * (sim - col_norm[j]).exp()
                    above = conf > cfg.thr
                    i, j, conf = i[above], j[above], conf[above]
                else:
                    conf = top[i].float()
                out["b_ids"].append(torch.full_like(i, b))
                for key, v in (("i_ids", i + start), ("j_ids", j), ("mconf", conf)):
                    out[key].append(v)
        if not out["b_ids"]:
            empty = feat0.new_zeros(0, dtype=torch.long)
            return {"b_ids": empty, "i_ids": empty, "j_ids": empty, "mconf": feat0.new_zeros(0)}
        return {k: torch.cat(v) for k, v in out.items()}

    def _select_full_one_pass(self, f0: torch.Tensor, f1: torch.Tensor, valid0: torch.Tensor,
                              valid1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Full mode of :meth:`select_chunked` for one image pair (operands (1, L, C), (1, S, C)) in one pass
        over the logits, without keeping or recomputing them: (i_ids, j_ids, mconf).

        conf = p_row * p_col <= p_row, so a match (conf > thr) has a row probability above thr: at most
        1 / thr entries per row. Pass 1 keeps these candidates (with a slack, so that they stay a superset
        whatever the rounding) and the log-normalisers; every other entry has conf < thr, below any match,
        so the row and column maxima and the mutual test are decided among the candidates, on the score
        2 sim - lse_S - lse_L of the two-pass path.
        """
        log_floor = math.log(self.cfg.thr) - 1e-3
        col_lse = _OnlineLogSumExp()
        found: list[tuple[torch.Tensor, ...]] = []
        for start in range(0, f0.shape[1], self.chunk_rows):
            sim = self._product(f0[:, start:start + self.chunk_rows], f1)[0]
            if (stats := _block_stats_kernel(sim, log_floor, col_lse)) is not None:
                row_lse, i, j = stats
            else:
                col_lse.update(sim)
                row_lse = _logsumexp_rows(sim)
                i, j = (sim >= (row_lse + log_floor)[:, None]).nonzero(as_tuple=True)  # in (i, j) order
            found.append((i + start, j, sim[i, j], row_lse[i]))
        i, j, sim, row_lse = (torch.cat(parts) for parts in zip(*found))
        col_norm = col_lse.result()[j]
        score = (2 * sim - row_lse) - col_norm
        row_top, col_top = (score.new_full((n,), -math.inf).scatter_reduce_(0, ids, score, "amax")
                            for n, ids in ((f0.shape[1], i), (f1.shape[1], j)))
        conf = (sim - row_lse).exp() * (sim - col_norm).exp()
        mutual = (score == row_top[i]) & (score == col_top[j])
        hit = (mutual & valid0[i] & valid1[j] & (conf > self.cfg.thr)).nonzero()[:, 0]
        i, j, conf = i[hit], j[hit], conf[hit]
        first = torch.ones_like(i, dtype=torch.bool)  # select() takes the first j of tied maxima
        first[1:] = i[1:] != i[:-1]
        return i[first], j[first], conf[first]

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

"""Pre-norm residual blocks (spec §5.3) and the RMSNorm they use (§10.2)."""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import nn

from ..config import VMatcherConfig
from .attention import DownsampledAttention
from .common import GridSize, OptionalKernels, map_pair, map_pair_grid, numpy_rows
from .mamba import MambaVisionMixer
from .mlp import GatedMLP

logger = logging.getLogger(__name__)


class RMSNorm(nn.Module):
    """x * rsqrt(mean(x^2) + eps) * w, computed in fp32; ``weight`` only, no bias."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor, out_dtype: torch.dtype | None = None) -> torch.Tensor:
        xf = x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight.float()
        return y.to(out_dtype or x.dtype)


_NUMBA = OptionalKernels(f"{__package__}._blocks_numba", "fused add + RMSNorm", "plain PyTorch ops", logger)


def use_fused_add_norm(x: torch.Tensor, residual: torch.Tensor) -> bool:
    """The bf16 inference case: bf16 mixer output, fp32 residual stream, on the CPU, no autograd."""
    return (not torch.is_grad_enabled() and x.device.type == "cpu" and x.dtype == torch.bfloat16
            and residual.dtype == torch.float32 and x.is_contiguous() and residual.is_contiguous()
            and x.shape == residual.shape and _NUMBA.get() is not None)


def fused_add_rms_norm(x: torch.Tensor, residual: torch.Tensor, weight: torch.Tensor,
                       eps: float) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(RMSNorm(x + residual) in bf16, x + residual in fp32) in one pass over the rows (the residual add,
    the fp32 norm and the bf16 rounding each cost a pass over the (B, L, 256) stream otherwise)."""
    out_residual = torch.empty(x.shape, dtype=torch.float32)
    out = torch.empty(x.shape, dtype=torch.bfloat16)
    if not _NUMBA.run("add_rms_norm", numpy_rows(x), numpy_rows(residual), weight.detach().float().numpy(),
                      np.float32(eps), numpy_rows(out_residual), numpy_rows(out), torch.get_num_threads()):
        return None  # the kernel failed (warned once): the caller takes the plain ops
    return out, out_residual


def row_to_column_major(tokens: torch.Tensor, hw: GridSize) -> torch.Tensor:
    b, _, c = tokens.shape
    return tokens.view(b, hw[0], hw[1], c).transpose(1, 2).reshape(b, -1, c)


def column_to_row_major(tokens: torch.Tensor, hw: GridSize) -> torch.Tensor:
    b, _, c = tokens.shape
    return tokens.view(b, hw[1], hw[0], c).transpose(1, 2).reshape(b, -1, c)


class Block(nn.Module):
    """r <- x + r; x <- mixer(RMSNorm(r)); ``mamba_v_s`` mixers see column-major tokens."""

    def __init__(self, kind: str, cfg: VMatcherConfig):
        super().__init__()
        m = cfg.mamba
        self.kind = kind
        self.norm = RMSNorm(m.d_model, m.norm_eps)
        if kind in ("mamba_v", "mamba_v_s"):
            self.model: nn.Module = MambaVisionMixer(m)
        elif kind == "mlp":
            self.model = GatedMLP(m.d_model, m.mlp_expand)
        elif kind in ("self", "cross"):
            a = cfg.attention
            self.model = DownsampledAttention(kind, m.d_model, a.num_heads, a.down_scale, a.rotary_emb_base)
        else:
            raise ValueError(f"unknown layer type {kind!r}")
        self.residual_in_fp32 = m.residual_in_fp32

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, r0: torch.Tensor | None, r1: torch.Tensor | None,
                hw0: GridSize, hw1: GridSize):
        if r0 is None:
            (h0, r0), (h1, r1) = map_pair(lambda x: self._prenorm(x, None), x0, x1)
        else:
            (h0, r0), (h1, r1) = map_pair(self._prenorm, (x0, r0), (x1, r1))
        if self.kind == "mamba_v_s":
            h0, h1 = map_pair_grid(row_to_column_major, h0, h1, hw0, hw1)
            y0, y1 = self.model(h0, h1, hw0[::-1], hw1[::-1])
            y0, y1 = map_pair_grid(column_to_row_major, y0, y1, hw0, hw1)
        else:
            y0, y1 = self.model(h0, h1, hw0, hw1)
        return y0, y1, r0, r1

    def _prenorm(self, x: torch.Tensor, residual: torch.Tensor | None):
        if residual is not None and use_fused_add_norm(x, residual):
            fused = fused_add_rms_norm(x, residual, self.norm.weight, self.norm.eps)
            if fused is not None:
                return fused
        residual = x if residual is None else x + residual
        if self.residual_in_fp32:
            residual = residual.float()
        return self.norm(residual, out_dtype=x.dtype), residual


def build_blocks(cfg: VMatcherConfig) -> nn.ModuleList:
    return nn.ModuleList(Block(kind, cfg) for kind in cfg.mamba.layer_pattern)


def run_blocks(blocks: nn.ModuleList, final_norm: RMSNorm, x0: torch.Tensor, x1: torch.Tensor,
               hw0: GridSize, hw1: GridSize) -> tuple[torch.Tensor, torch.Tensor]:
    """The whole stack: [r <- r + x; x <- mixer(norm(r))] * n, then final_norm(x + r) in fp32."""
    r0 = r1 = None
    for block in blocks:
        x0, x1, r0, r1 = block(x0, x1, r0, r1, hw0, hw1)
    return map_pair(lambda x, r: final_norm(x + r, torch.float32), (x0, r0), (x1, r1))

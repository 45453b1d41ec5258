"""Pre-norm residual blocks and the RMSNorm they use."""

from __future__ import annotations

import torch
from torch import nn

from ..config import VMatcherConfig
from .attention import DownsampledAttention
from .common import GridSize, map_pair, map_pair_grid
from .mamba import MambaVisionMixer
from .mlp import GatedMLP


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

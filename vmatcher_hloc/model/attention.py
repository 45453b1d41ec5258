"""Downsampled multi-head attention with 1-D rotary embedding on self-attention.

Each image's token grid is bilinearly resized to 1/``down_scale`` (i.e. 1/32 of the image), attended
(self: within the image; cross: to the other image), projected and resized back to the exact grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .common import GridSize, map_pair, map_pair_grid, map_to_tokens, tokens_to_map


class RotaryEmbedding(nn.Module):
    """Non-interleaved ("rotate-half") RoPE over the flattened position index, as flash-attn's module."""

    def __init__(self, dim: int, base: float = 10000.0):
        super().__init__()
        self.dim, self.base = dim, base
        inv_freq = 1.0 / (base ** (torch.arange(0, dim, 2, dtype=torch.float32) / dim))
        self.register_buffer("inv_freq", inv_freq, persistent=False)  # not in the official state_dict

    def cos_sin(self, length: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        positions = torch.arange(length, device=device, dtype=torch.float32)
        freqs = torch.outer(positions, self.inv_freq.to(device=device, dtype=torch.float32))
        return freqs.cos(), freqs.sin()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, L, heads, dim); rotates the first ``dim`` channels of every head."""
        cos, sin = self.cos_sin(x.shape[1], x.device)
        cos, sin = cos[:, None].to(x.dtype), sin[:, None].to(x.dtype)
        rot, rest = x[..., :self.dim], x[..., self.dim:]
        x1, x2 = rot.chunk(2, dim=-1)
        rotated = torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
        return torch.cat([rotated, rest], dim=-1) if rest.shape[-1] else rotated


class DownsampledAttention(nn.Module):
    """``self`` or ``cross`` attention block mixer; parameters ``in_proj`` (qkv) and ``out_proj``."""

    def __init__(self, kind: str, d_model: int = 256, num_heads: int = 8, down_scale: int = 4,
                 rotary_base: float = 10000.0):
        super().__init__()
        assert kind in ("self", "cross")
        self.kind, self.num_heads, self.down_scale = kind, num_heads, down_scale
        self.head_dim = d_model // num_heads
        self.in_proj = nn.Linear(d_model, 3 * d_model, bias=False)
        self.out_proj = nn.Linear(d_model, d_model, bias=False)
        # 1-D RoPE on self-attention only; rotary dim = d_model / num_heads = head_dim
        self.rotary_emb = RotaryEmbedding(self.head_dim, rotary_base) if kind == "self" else None

    def _down(self, tokens: torch.Tensor, hw: GridSize) -> torch.Tensor:
        size = (hw[0] // self.down_scale, hw[1] // self.down_scale)
        grid = F.interpolate(tokens_to_map(tokens, hw), size=size, mode="bilinear", align_corners=False)
        return map_to_tokens(grid)

    def _qkv(self, tokens: torch.Tensor) -> tuple[torch.Tensor, ...]:
        b, length, _ = tokens.shape
        q, k, v = self.in_proj(tokens).view(b, length, 3, self.num_heads, self.head_dim).unbind(2)
        if self.rotary_emb is not None:
            q, k = self.rotary_emb(q), self.rotary_emb(k)
        return q, k, v

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        scores = torch.einsum("bthd,bshd->bhts", q, k * self.head_dim ** -0.5)
        attn = scores.float().softmax(dim=-1).to(v.dtype)
        context = torch.einsum("bhts,bshd->bthd", attn, v)
        return context.flatten(2)

    def _up(self, tokens: torch.Tensor, hw: GridSize) -> torch.Tensor:
        size = (hw[0] // self.down_scale, hw[1] // self.down_scale)
        grid = tokens_to_map(self.out_proj(tokens), size)
        return map_to_tokens(F.interpolate(grid, size=hw, mode="bilinear", align_corners=False))

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, hw0: GridSize, hw1: GridSize):
        (q0, k0, v0), (q1, k1, v1) = map_pair_grid(lambda x, hw: self._qkv(self._down(x, hw)), x0, x1, hw0, hw1)
        if self.kind == "self":
            ctx0, ctx1 = map_pair(self._attend, (q0, k0, v0), (q1, k1, v1))
        else:
            ctx0, ctx1 = map_pair(self._attend, (q0, k1, v1), (q1, k0, v0))
        return map_pair_grid(self._up, ctx0, ctx1, hw0, hw1)

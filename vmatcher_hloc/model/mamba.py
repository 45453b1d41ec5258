"""MambaVision mixer: selective scan on one half of the channels, concat with the other.

The same module serves ``mamba_v`` (row-major tokens) and ``mamba_v_s`` (the Block hands it column-major
tokens). ``bidirectional=True`` adds a second scan over the reversed sequence with its own ``*_b`` weights.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..config import MambaConfig
from .common import GridSize, ScratchBuffers, fused_dtype, map_pair
from .scan import selective_scan


def depthwise_conv_silu(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """SiLU(depthwise 'same' conv1d) of time-major (B, L, C) tokens with a (C, 1, k) weight, no bias ->
    (B, L, C). Run as a conv2d on the tokens seen as a channels-last (B, C, 1, L) image, whose result is
    time-major again: nothing is transposed."""
    dtype = fused_dtype(x, weight)
    if dtype is not None:  # one oneDNN kernel: the conv with SiLU as a post-op
        image = x.to(dtype).transpose(1, 2).unsqueeze(2)  # (B, C, 1, L), channels-last strides
        out = torch.ops.mkldnn._convolution_pointwise(
            image, weight.to(dtype).unsqueeze(2), None, [0, weight.shape[-1] // 2], [1, 1], [1, 1],
            weight.shape[0], "swish", [], "")
        return out.squeeze(2).transpose(1, 2)
    image = x.transpose(1, 2).unsqueeze(2)  # (B, C, 1, L), channels-last strides
    out = F.conv2d(image, weight.unsqueeze(2), padding=(0, weight.shape[-1] // 2), groups=weight.shape[0])
    return F.silu(out).squeeze(2).transpose(1, 2)


class MambaVisionMixer(nn.Module):
    def __init__(self, cfg: MambaConfig):
        super().__init__()
        self.cfg = cfg
        half, n, rank = cfg.d_inner // 2, cfg.d_state, cfg.dt_rank
        self.in_proj = nn.Linear(cfg.d_model, cfg.d_inner, bias=False)
        self.out_proj = nn.Linear(cfg.d_inner, cfg.d_model, bias=False)
        directions = ("", "_b") if cfg.bidirectional else ("",)
        for suffix in directions:
            self.register_parameter(f"A_log{suffix}", nn.Parameter(
                torch.log(torch.arange(1, n + 1, dtype=torch.float32)).repeat(half, 1)))
            self.register_parameter(f"D{suffix}", nn.Parameter(torch.ones(half)))
            self.add_module(f"x_proj{suffix}", nn.Linear(half, rank + 2 * n, bias=False))
            self.add_module(f"dt_proj{suffix}", self._init_dt_proj(rank, half))
            # upstream builds the convs with bias=conv_bias // 2 == 0: no conv bias (quirk)
            for branch in ("x", "z"):
                self.add_module(f"conv1d_{branch}{suffix}", nn.Conv1d(
                    half, half, cfg.d_conv, padding=cfg.d_conv // 2, groups=half, bias=False))
        self.directions = directions
        self.scratch = ScratchBuffers()

    def __getstate__(self) -> dict:
        return {**self.__dict__, "scratch": ScratchBuffers()}  # kept intermediates are no part of a copy

    def _init_dt_proj(self, rank: int, width: int) -> nn.Linear:
        cfg = self.cfg
        proj = nn.Linear(rank, width, bias=True)
        nn.init.uniform_(proj.weight, -rank ** -0.5, rank ** -0.5)
        dt = torch.exp(torch.rand(width) * (math.log(cfg.dt_max) - math.log(cfg.dt_min)) + math.log(cfg.dt_min))
        dt = dt.clamp(min=cfg.dt_init_floor)
        with torch.no_grad():
            proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus
        return proj

    def _branch(self, xz: torch.Tensor, suffix: str) -> torch.Tensor:
        """One scan direction on time-major (B, L, d_inner) activations -> (B, L, d_inner).

        Time-major throughout (the layout of the projections and of the CPU scan kernel); the scan's
        (B, D, L) arguments are transposed views.
        """
        # conv1d_x on channels 0..127 and conv1d_z on 128..255: one depthwise conv over both halves
        weight = torch.cat([getattr(self, f"conv1d_x{suffix}").weight, getattr(self, f"conv1d_z{suffix}").weight])
        x, z = depthwise_conv_silu(xz, weight).chunk(2, dim=-1)
        x_proj, dt_proj = getattr(self, f"x_proj{suffix}"), getattr(self, f"dt_proj{suffix}")
        n, rank = self.cfg.d_state, self.cfg.dt_rank
        dt_low, B, C = F.linear(x, x_proj.weight).split([rank, n, n], dim=-1)
        dt = F.linear(dt_low, dt_proj.weight)
        A = -torch.exp(getattr(self, f"A_log{suffix}").float())
        # dt_proj's bias is added by dt_proj and again by the scan as delta_bias (quirk): twice, in the scan
        y = selective_scan(x.transpose(1, 2), dt.transpose(1, 2), A, B.transpose(1, 2), C.transpose(1, 2),
                           getattr(self, f"D{suffix}").float(), delta_bias=2 * dt_proj.bias.float(),
                           delta_softplus=True)
        # concat, not gate, of SiLU(conv(z)) (MambaVision)
        return torch.cat([y.transpose(1, 2).to(z.dtype), z], dim=-1)

    def forward_single(self, u: torch.Tensor) -> torch.Tensor:
        xz_out = self.scratch.for_inputs(u, self.in_proj.weight)("a", (*u.shape[:-1], self.cfg.d_inner))
        if xz_out is None:
            xz = self.in_proj(u)
        else:  # a large map: the projection into a kept buffer
            xz = torch.mm(u.reshape(-1, u.shape[-1]), self.in_proj.weight.t(),
                          out=xz_out.view(-1, xz_out.shape[-1])).view(xz_out.shape)
        y = self._branch(xz, "")
        if self.cfg.bidirectional:
            y = y + self._branch(xz.flip(1), "_b").flip(1)
            if self.cfg.divide_output:
                y = y / 2
        return self.out_proj(y)

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, hw0: GridSize, hw1: GridSize):
        return map_pair(self.forward_single, x0, x1)

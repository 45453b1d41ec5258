"""Gated MLP block mixer: out = fc2(a * SiLU(g)) with [a, g] = fc1(x), no biases."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .common import GridSize, map_pair, needs_grad


class GatedMLP(nn.Module):
    def __init__(self, d_model: int = 256, expand: int = 2):
        super().__init__()
        hidden = expand * d_model
        self.fc1 = nn.Linear(d_model, 2 * hidden, bias=False)
        self.fc2 = nn.Linear(hidden, d_model, bias=False)

    def forward_single(self, x: torch.Tensor) -> torch.Tensor:
        # fc1 as its two row halves (contiguous weight views): silu / mul over the strided chunks of one
        # (N, 2 * hidden) output are slower
        w_a, w_gate = self.fc1.weight.chunk(2, dim=0)
        if needs_grad(x, w_a):
            return self.fc2(F.linear(x, w_a) * F.silu(F.linear(x, w_gate)))
        hidden = F.silu(F.linear(x, w_gate), inplace=True)  # no autograd graph: in place
        return self.fc2(hidden.mul_(F.linear(x, w_a)))

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, hw0: GridSize, hw1: GridSize):
        return map_pair(self.forward_single, x0, x1)

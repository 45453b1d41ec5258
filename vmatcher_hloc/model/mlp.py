"""Gated MLP block mixer: out = fc2(a * SiLU(g)) with [a, g] = fc1(x), no biases."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .common import GridSize, ScratchBuffers, map_pair, needs_grad


class GatedMLP(nn.Module):
    def __init__(self, d_model: int = 256, expand: int = 2):
        super().__init__()
        hidden = expand * d_model
        self.fc1 = nn.Linear(d_model, 2 * hidden, bias=False)
        self.fc2 = nn.Linear(hidden, d_model, bias=False)
        self.scratch = ScratchBuffers()

    def __getstate__(self) -> dict:
        return {**self.__dict__, "scratch": ScratchBuffers()}  # kept intermediates are no part of a copy

    def forward_single(self, x: torch.Tensor) -> torch.Tensor:
        # fc1 as its two row halves (contiguous weight views): silu / mul over the strided chunks of one
        # (N, 2 * hidden) output are slower
        w_a, w_gate = self.fc1.weight.chunk(2, dim=0)
        if needs_grad(x, w_a):
            return self.fc2(F.linear(x, w_a) * F.silu(F.linear(x, w_gate)))
        get = self.scratch.for_inputs(x)
        shape = (*x.shape[:-1], w_gate.shape[0])
        gate_out, a_out = get("a", shape), get("b", shape)
        if gate_out is None:
            hidden = F.silu(F.linear(x, w_gate), inplace=True)  # no autograd graph: in place
            return self.fc2(hidden.mul_(F.linear(x, w_a)))
        rows = x.reshape(-1, x.shape[-1])  # large maps: the two products into kept buffers
        hidden = F.silu(torch.mm(rows, w_gate.t(), out=gate_out.view(-1, shape[-1])), inplace=True)
        hidden.mul_(torch.mm(rows, w_a.t(), out=a_out.view(-1, shape[-1])))
        return self.fc2(hidden.view(shape))

    def forward(self, x0: torch.Tensor, x1: torch.Tensor, hw0: GridSize, hw1: GridSize):
        return map_pair(self.forward_single, x0, x1)

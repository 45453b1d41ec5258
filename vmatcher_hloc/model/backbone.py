"""VGG-style backbone: nine Conv3x3(+bias)+BN+ReLU blocks, taps at 1/2, 1/4 and 1/8."""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from .common import ScratchBuffers, conv_act

#: (in, out, stride) of block_1 ... block_9
_BLOCKS = ((1, 64, 2), (64, 64, 1), (64, 64, 1),
           (64, 128, 2), (128, 128, 1), (128, 128, 1),
           (128, 256, 2), (256, 256, 1), (256, 256, 1))
_TAPS = {3: "feats_x1", 6: "feats_x2", 9: "feats_c"}


def fuse_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """Eval-mode Conv+BN fusion: w' = w*g/sqrt(v+eps), b' = (b-m)*g/sqrt(v+eps) + beta."""
    fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                      conv.dilation, conv.groups, bias=True).to(conv.weight.device)
    factor = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    with torch.no_grad():
        fused.weight.copy_(conv.weight * factor.reshape(-1, 1, 1, 1))
        fused.bias.copy_((bias - bn.running_mean) * factor + bn.bias)
    return fused


class ConvBlock(nn.Module):
    """``layer = Sequential(conv, bn)`` then ReLU; ``layer`` becomes one conv after :meth:`fuse`."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.layer: nn.Module = nn.Sequential(OrderedDict(
            conv=nn.Conv2d(cin, cout, 3, stride, padding=1, bias=True), bn=nn.BatchNorm2d(cout)))

    def forward(self, x: torch.Tensor, buffer: torch.Tensor | None = None) -> torch.Tensor:
        """``buffer``: a kept tensor of the output's shape the fused conv may write into (:func:`conv_act`)."""
        if isinstance(self.layer, nn.Conv2d):  # fused BN: conv + ReLU as one oneDNN kernel where it applies
            return conv_act(self.layer, x, "relu", buffer=buffer)
        return F.relu(self.layer(x), inplace=True)

    def fuse(self) -> None:
        if isinstance(self.layer, nn.Sequential):
            self.layer = fuse_conv_bn(self.layer.conv, self.layer.bn)


class VGGBackbone(nn.Module):
    """Returns ``{'feats_c': 1/8 (256 ch), 'feats_x2': 1/4 (128 ch), 'feats_x1': 1/2 (64 ch)}``."""

    def __init__(self) -> None:
        super().__init__()
        for i, (cin, cout, stride) in enumerate(_BLOCKS, start=1):
            self.add_module(f"block_{i}", ConvBlock(cin, cout, stride))
        self.scratch = ScratchBuffers()

    def __getstate__(self) -> dict:
        return {**self.__dict__, "scratch": ScratchBuffers()}  # kept intermediates are no part of a copy

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        get = self.scratch.for_inputs(image)  # kept outputs of the blocks that are no tap (fp32 CPU inference)
        x, out = image, {}
        for i, (_, cout, stride) in enumerate(_BLOCKS, start=1):
            shape = (x.shape[0], cout, -(-x.shape[2] // stride), -(-x.shape[3] // stride))
            buffer = None if i in _TAPS else get("a" if i % 3 == 1 else "b", shape)  # the taps: fresh tensors
            if i == 1:  # block_1 (1 -> 64 channels, cheap) computes in float32 under autocast: bf16 costs accuracy
                with torch.autocast(image.device.type, enabled=False):
                    x = self.block_1(image.float(), buffer)
            else:
                x = getattr(self, f"block_{i}")(x, buffer)
            if i in _TAPS:
                out[_TAPS[i]] = x
        return out

    def fuse(self) -> None:
        """Fold every BN into its conv (inference only; checkpoints are loaded before this)."""
        assert not self.training, "BN fusion needs eval mode"
        for i in range(1, len(_BLOCKS) + 1):
            getattr(self, f"block_{i}").fuse()

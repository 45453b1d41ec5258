"""VGG-style backbone (spec §5.2): nine Conv3x3(+bias)+BN+ReLU blocks, taps at 1/2, 1/4 and 1/8."""

from __future__ import annotations

import logging
from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from .common import OptionalKernels, _fused_dtype, conv_act, numpy_rows

logger = logging.getLogger(__name__)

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


_NUMBA = OptionalKernels(f"{__package__}._backbone_numba", "first-block conv kernel", "oneDNN's conv", logger)


def first_block_kernel(conv: nn.Conv2d, image: torch.Tensor, dtype: torch.dtype) -> torch.Tensor | None:
    """``relu(conv(image))`` for the fused 1 -> C, 3x3, stride-2 conv of block_1 by a numba kernel, as a
    channels-last (B, C, H/2, W/2) map of ``dtype`` (float32, or bf16 rounded once from the float32 sum);
    None where it does not apply (autograd, GPU, no numba). Two 640x480 images, 2 threads, this CPU:
    oneDNN's conv + ReLU 67-70 ms (+ 5 ms for the bf16 cast), the kernel 37 ms to a float32 map (8 ms of
    it compute, the rest first-touch page faults on the 39 MB output) and 10.5 ms to a bf16 one."""
    if (image.device.type != "cpu" or torch.is_grad_enabled() or conv.bias is None or image.shape[1] != 1
            or conv.stride != (2, 2) or conv.padding != (1, 1) or dtype not in (torch.float32, torch.bfloat16)
            or _NUMBA.get() is None):
        return None
    n, _, h, w = image.shape
    padded = F.pad(image[:, 0].float(), (1, 1, 1, 1)).contiguous()
    weight = conv.weight.detach().float().reshape(conv.out_channels, 9).t().contiguous()
    out = torch.empty(n, (h + 1) // 2, (w + 1) // 2, conv.out_channels, dtype=dtype)
    if not _NUMBA.run("conv3x3_s2_relu", padded.numpy(), weight.numpy(), conv.bias.detach().float().numpy(),
                      numpy_rows(out).reshape(out.shape), torch.get_num_threads()):
        return None
    return out.permute(0, 3, 1, 2)


class ConvBlock(nn.Module):
    """``layer = Sequential(conv, bn)`` then ReLU; ``layer`` becomes one conv after :meth:`fuse`."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.layer: nn.Module = nn.Sequential(OrderedDict(
            conv=nn.Conv2d(cin, cout, 3, stride, padding=1, bias=True), bn=nn.BatchNorm2d(cout)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if isinstance(self.layer, nn.Conv2d):  # fused: conv + ReLU as one kernel at inference
            return conv_act(self.layer, x, "relu")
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

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        # block_1 computes in float32 under autocast (its conv is 1 -> 64 channels, ~0.1 GFLOP at 640x480): in
        # bf16 it alone cost 0.06 of the held-out homography AUC@3 (0.52 -> 0.60 with it in fp32, fp32 net: 0.58)
        dtype = _fused_dtype(image)
        x = None if dtype is None or not isinstance(self.block_1.layer, nn.Conv2d) else (
            first_block_kernel(self.block_1.layer, image, dtype))
        if x is None:
            with torch.autocast(image.device.type, enabled=False):
                x = self.block_1(image.float())
        out = {}
        for i in range(2, len(_BLOCKS) + 1):
            x = getattr(self, f"block_{i}")(x)
            if i in _TAPS:
                out[_TAPS[i]] = x
        return out

    def fuse(self) -> None:
        """Fold every BN into its conv (inference only; checkpoints are loaded before this)."""
        assert not self.training, "BN fusion needs eval mode"
        for i in range(1, len(_BLOCKS) + 1):
            getattr(self, f"block_{i}").fuse()

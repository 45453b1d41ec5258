"""Helpers shared by the model parts."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

Tensor = torch.Tensor
GridSize = tuple[int, int]


def map_pair(fn: Callable[..., Any], args0: Tensor | tuple[Tensor, ...],
             args1: Tensor | tuple[Tensor, ...]) -> tuple[Any, Any]:
    """Apply ``fn`` to each image's argument(s), as one batch when all shapes agree.

    ``args0``/``args1`` are a tensor or a tuple of tensors (the arguments of ``fn`` for image 0 / 1).
    The output may be a tensor, a tuple or a dict of tensors; it is split back per image (as views, so
    a following ``map_pair`` joins them again without a copy).
    """
    args0 = args0 if isinstance(args0, tuple) else (args0,)
    args1 = args1 if isinstance(args1, tuple) else (args1,)
    if any(a.shape != b.shape for a, b in zip(args0, args1)):
        return fn(*args0), fn(*args1)
    n = args0[0].shape[0]
    out = fn(*(join_halves(a, b) for a, b in zip(args0, args1)))
    if isinstance(out, torch.Tensor):
        return out[:n], out[n:]
    if isinstance(out, dict):
        return {k: v[:n] for k, v in out.items()}, {k: v[n:] for k, v in out.items()}
    return tuple(o[:n] for o in out), tuple(o[n:] for o in out)


def needs_grad(*tensors: Tensor | None) -> bool:
    """Whether autograd records operations on these tensors (so no in-place or aliasing tricks on them)."""
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def join_halves(a: Tensor, b: Tensor) -> Tensor:
    """``torch.cat([a, b])``; without autograd a view, without copying, when ``a`` and ``b`` are the two
    consecutive halves of one dense tensor (what :func:`map_pair` returns), in any memory format."""
    if needs_grad(a, b) or a.dtype != b.dtype or a.shape[1:] != b.shape[1:] or a.stride() != b.stride():
        return torch.cat([a, b])
    dense = a.is_contiguous() or (a.ndim == 4 and a.is_contiguous(memory_format=torch.channels_last))
    batch_bytes = a.stride(0) * a.shape[0] * a.element_size()
    if (dense and a.numel() and a.stride(0) * a.shape[0] == a.numel()
            and a.untyped_storage().data_ptr() == b.untyped_storage().data_ptr()
            and b.data_ptr() == a.data_ptr() + batch_bytes):
        return a.as_strided((a.shape[0] + b.shape[0], *a.shape[1:]), a.stride())
    return torch.cat([a, b])


def map_pair_grid(fn: Callable[[Tensor, GridSize], Any], x0: Tensor, x1: Tensor, hw0: GridSize,
                  hw1: GridSize) -> tuple[Any, Any]:
    """:func:`map_pair` for ``fn(tokens, grid_size)``: one batch when both images have the same grid."""
    if hw0 == hw1:
        return map_pair(lambda x: fn(x, hw0), x0, x1)
    return fn(x0, hw0), fn(x1, hw1)


def numpy_rows(t: Tensor) -> np.ndarray:
    """A contiguous CPU tensor as (N, last dim) numpy rows without a copy, for numba kernels; bf16 as
    its uint16 bits (numpy and numba have no bf16)."""
    rows = t.view(-1, t.shape[-1])
    return rows.view(torch.int16).numpy().view(np.uint16) if t.dtype == torch.bfloat16 else rows.numpy()


def tokens_to_map(tokens: Tensor, hw: GridSize) -> Tensor:
    """(B, H*W, C) row-major tokens -> (B, C, H, W)."""
    b, _, c = tokens.shape
    return tokens.transpose(1, 2).reshape(b, c, hw[0], hw[1])


def map_to_tokens(feature_map: Tensor) -> Tensor:
    """(B, C, H, W) -> (B, H*W, C) row-major tokens."""
    return feature_map.flatten(2).transpose(1, 2)


def fused_dtype(x: Tensor, *params: Tensor | None) -> torch.dtype | None:
    """The dtype a fused oneDNN op on input ``x`` with weights ``params`` runs in, or None where the plain
    ops run (the ``onednn`` backend of :mod:`.kernels` does not apply: switched off, GPU, no oneDNN post-op
    kernels, or a gradient is needed for the input or a weight: the fused ops have no backward)."""
    from .kernels import applies

    if not _HAS_POINTWISE_CONV or applies("onednn", x, *params) is None:
        return None
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    if dtype == torch.bfloat16 and not _HAS_ONEDNN_BF16:
        return None
    return dtype if dtype in (torch.float32, torch.bfloat16) else None


#: glibc serves allocations above this many bytes (its largest dynamic mmap threshold) as fresh mappings, which
#: are page-faulted in on every use: a kept buffer (:class:`ScratchBuffers`) saves that pass over the memory
MMAP_THRESHOLD_BYTES = 32 * 2 ** 20


class ScratchBuffers:
    """Large float32 intermediates of inference kept between forwards, per thread and slot.

    Tensors above :data:`MMAP_THRESHOLD_BYTES` come back from glibc as fresh memory that is page-faulted in on
    every call; at mapping resolutions that costs as much as a convolution filling it. :meth:`for_inputs` hands
    out such buffers (None for smaller ones, and outside float32 CPU inference); a slot grows to the largest
    size asked for. The model uses two slots, "a" and "b", shared by all its parts (:meth:`share`): a slot
    holds an intermediate that is dead before its user returns, and an operation never writes the slot it
    reads. Outputs that leave a module (backbone taps, fine maps, layer outputs) are fresh tensors. Modules
    holding one drop it from copies and pickles (it is no part of their state)."""

    def __init__(self) -> None:
        self._store: dict[tuple[int, str], Tensor] = {}

    def for_inputs(self, *inputs: Tensor) -> Callable[[str, tuple[int, ...]], Tensor | None]:
        """``get(name, shape)`` for a forward on these inputs: a kept float32 tensor of ``shape``
        (uninitialised; (N, C, H, W) channels-last, other shapes contiguous) where they are float32 CPU tensors
        outside autograd and autocast and it exceeds the mmap threshold, else None."""
        x = inputs[0]
        plain = (x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")
                 and not needs_grad(*inputs))
        return self.get if plain else (lambda name, shape: None)

    def get(self, name: str, shape: tuple[int, ...]) -> Tensor | None:
        size = math.prod(shape)
        if size * 4 <= MMAP_THRESHOLD_BYTES:
            return None  # glibc reuses such blocks from its heap
        key = (threading.get_ident(), name)
        flat = self._store.get(key)
        if flat is None or flat.numel() < size:
            flat = self._store[key] = torch.empty(size)
        if len(shape) == 4:
            n, c, h, w = shape
            return flat[:size].view(n, h, w, c).permute(0, 3, 1, 2)
        return flat[:size].view(shape)

    def share(self, module: nn.Module) -> None:
        """Make every submodule of ``module`` that keeps buffers use this one (its parts run one after
        another, so two slots serve the whole model)."""
        for sub in module.modules():
            if isinstance(getattr(sub, "scratch", None), ScratchBuffers):
                sub.scratch = self


def fits(buffer: Tensor | None, shape: tuple[int, ...], dtype: torch.dtype) -> bool:
    """Whether ``buffer`` can take an output of this shape and dtype in place (channels-last)."""
    return (buffer is not None and tuple(buffer.shape) == tuple(shape) and buffer.dtype == dtype
            and buffer.is_contiguous(memory_format=torch.channels_last))


def conv_act(conv: nn.Conv2d, x: Tensor, act: str = "relu", slope: float = 0.01,
             buffer: Tensor | None = None) -> Tensor:
    """``act(conv(x))`` for ``act`` in none / relu / leaky_relu: by :func:`winograd_conv3x3` where it applies,
    else one oneDNN kernel (the activation as a post-op) where the ``onednn`` backend applies, else plain ops.
    ``buffer``: a kept channels-last tensor of the output's shape and dtype that the first two write into."""
    y = winograd_conv3x3(conv, x, act, slope, buffer)
    if y is not None:
        return y
    if act == "none":
        return conv(x)
    dtype = fused_dtype(x, conv.weight, conv.bias)
    if dtype is not None and conv.padding_mode == "zeros":
        bias = conv.bias.to(dtype) if conv.bias is not None else None
        if fits(buffer, (x.shape[0], conv.out_channels, *_conv_output_size(conv, x)), dtype):
            # oneDNN's in-place form computes act(conv(x) + other) into other: zeroing a kept buffer is cheaper
            # than page-faulting a fresh one in
            return torch.ops.mkldnn._convolution_pointwise_.binary(
                buffer.zero_(), x.to(dtype), conv.weight.to(dtype), bias, conv.padding, conv.stride, conv.dilation,
                conv.groups, "add", 1.0, act, [slope] if act == "leaky_relu" else [], "")
        return torch.ops.mkldnn._convolution_pointwise(
            x.to(dtype), conv.weight.to(dtype), bias, conv.padding, conv.stride, conv.dilation, conv.groups,
            act, [slope] if act == "leaky_relu" else [], "")
    y = conv(x)
    return F.relu(y) if act == "relu" else F.leaky_relu(y, slope)


def _conv_output_size(conv: nn.Conv2d, x: Tensor) -> tuple[int, int]:
    return tuple((size + 2 * p - d * (k - 1) - 1) // s + 1 for size, p, d, k, s in
                 zip(x.shape[2:], conv.padding, conv.dilation, conv.kernel_size, conv.stride))


def conv_add(conv: nn.Conv2d, x: Tensor, other: Tensor) -> Tensor:
    """``conv(x) + other``: one oneDNN kernel (the sum as a post-op) where the ``onednn`` backend applies."""
    dtype = fused_dtype(x, conv.weight, conv.bias, other)
    if dtype is not None and conv.padding_mode == "zeros" and other.shape == (x.shape[0], conv.out_channels,
                                                                              *x.shape[2:]):
        bias = conv.bias.to(dtype) if conv.bias is not None else None
        return torch.ops.mkldnn._convolution_pointwise.binary(
            x.to(dtype), other.to(dtype), conv.weight.to(dtype), bias, conv.padding, conv.stride, conv.dilation,
            conv.groups, "add", None, None, [], None)
    return conv(x) + other


def _winograd_min_channels() -> int:
    """Winograd pays from this many input channels on (benchmarks/bench_winograd.py, docs/BENCHMARKS.md). With
    64 inputs the transforms weigh most: on AVX-512, whose direct convolution is faster, it lost (0.49-0.80x);
    on AVX2 (AMD Zen 3) it gains 1.4x per conv and 2-4 % of the whole forward."""
    return 64 if torch.backends.cpu.get_cpu_capability() == "AVX2" else 128


WINOGRAD_MIN_CHANNELS = _winograd_min_channels()
#: output tiles (4 x 4 pixels) transformed and multiplied per block: the block's buffers stay in cache and
#: under glibc's mmap threshold (fresh, page-faulting memory otherwise)
WINOGRAD_TILES_PER_BLOCK = 320
# F(4x4, 3x3) kernel transform G (Lavin & Gray, points 0, +-1, +-2)
_WINOGRAD_G = ((1 / 4, 0, 0), (-1 / 6, -1 / 6, -1 / 6), (-1 / 6, 1 / 6, -1 / 6), (1 / 24, 1 / 12, 1 / 6),
               (1 / 24, -1 / 12, 1 / 6), (0, 0, 1))


def winograd_pays(conv: nn.Conv2d, x: Tensor) -> bool:
    """Whether :func:`winograd_conv3x3` runs ``conv`` on ``x``: a 3x3 / stride 1 / padding 1 convolution with
    at least :data:`WINOGRAD_MIN_CHANNELS` inputs, float32 NHWC inference on the CPU (no autocast, no
    gradient: the ``winograd`` backend of :mod:`.kernels` applies)."""
    from .kernels import applies

    if (conv.kernel_size != (3, 3) or conv.stride != (1, 1) or conv.padding != (1, 1) or conv.dilation != (1, 1)
            or conv.groups != 1 or conv.padding_mode != "zeros" or conv.in_channels < WINOGRAD_MIN_CHANNELS):
        return False
    if x.dtype != torch.float32 or conv.weight.dtype != torch.float32 or torch.is_autocast_enabled("cpu"):
        return False
    if x.ndim != 4 or x.numel() == 0 or x.shape[1] != conv.in_channels or conv.weight.shape[1] != x.shape[1]:
        return False  # empty input or wrong channel counts: the direct convolution's result or error
    if not x.is_contiguous(memory_format=torch.channels_last):
        return False
    return applies("winograd", x, conv.weight, conv.bias) is not None


def winograd_weights(conv: nn.Conv2d) -> Tensor:
    """The transformed kernel G g G^T of ``conv`` as (36, in, out), cached on the module for its current
    weights. The cache key is the weight's storage, shape and a random projection of its values, so any
    write to the weights (``.data``, fused optimizers, inference tensors without a version) is seen, for a
    dot product per call (~0.1 ms against the convolution's tens)."""
    w = conv.weight.detach()
    key = (w.data_ptr(), tuple(w.shape), float(w.reshape(-1) @ _projection(w.numel())))
    cached = conv.__dict__.get("_winograd_cache")
    if cached is None or cached[0] != key:
        g = torch.tensor(_WINOGRAD_G, dtype=torch.float64)
        u = (g @ w.double() @ g.T).permute(2, 3, 1, 0).reshape(36, w.shape[1], w.shape[0])
        cached = conv.__dict__["_winograd_cache"] = (key, u.float().contiguous())
    return cached[1]


_PROJECTIONS: dict[int, Tensor] = {}


def _projection(n: int) -> Tensor:
    """A fixed random float32 vector of length ``n`` (the weight fingerprint of :func:`winograd_weights`)."""
    if n not in _PROJECTIONS:
        _PROJECTIONS[n] = torch.rand(n, generator=torch.Generator().manual_seed(n), dtype=torch.float32) + 0.5
    return _PROJECTIONS[n]


def winograd_conv3x3(conv: nn.Conv2d, x: Tensor, act: str = "none", slope: float = 0.01,
                     buffer: Tensor | None = None) -> Tensor | None:
    """``act(conv(x))`` by Winograd F(4x4, 3x3): per block of output tiles, the numba input transform, 36
    GEMMs (``torch.bmm``) and the output transform with bias and activation. 4x fewer multiplications than
    the direct convolution, with float32 errors of ~1e-5 of the output's range (direct: ~2e-6). None where
    it does not apply (:func:`winograd_pays`) or a kernel failed (the caller then runs the convolution).
    ``buffer``: a channels-last float32 tensor of the output's shape to write into (a kept scratch tensor:
    a fresh one above glibc's mmap threshold, 32 MB, page-faults on every call), else a new one."""
    from . import kernels

    if not winograd_pays(conv, x):
        return None
    n, _, height, width = x.shape
    tiles_h, tiles_w = -(-height // 4), -(-width // 4)
    u = winograd_weights(conv)
    bias = (conv.bias.detach() if conv.bias is not None else x.new_zeros(conv.out_channels)).contiguous()
    shape = (n, conv.out_channels, height, width)
    y = buffer if fits(buffer, shape, x.dtype) else torch.empty(shape, dtype=x.dtype, device=x.device,
                                                               memory_format=torch.channels_last)
    rows = max(1, WINOGRAD_TILES_PER_BLOCK // tiles_w)
    v = x.new_empty(36, rows * tiles_w, conv.in_channels)
    m = x.new_empty(36, rows * tiles_w, conv.out_channels)
    threads = torch.get_num_threads()
    x_hwc, y_hwc = x.detach().permute(0, 2, 3, 1), y.permute(0, 2, 3, 1)
    for k in range(n):
        image, out = x_hwc[k].numpy(), y_hwc[k].numpy()
        for row0 in range(0, tiles_h, rows):
            count = min(rows, tiles_h - row0)
            if not kernels.run("winograd", "input_transform", image, v.numpy(), tiles_w, row0, count, threads):
                return None
            used = count * tiles_w
            torch.bmm(v[:, :used], u, out=m[:, :used])
            if not kernels.run("winograd", "output_transform", m.numpy(), bias.numpy(), out, tiles_w, act, slope,
                               row0, count, threads):
                return None
    return y


def _has_pointwise_conv() -> bool:
    try:
        return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
    except (AttributeError, RuntimeError):
        return False


def _has_onednn_bf16() -> bool:
    """Whether oneDNN runs bf16 convolutions on this CPU (AVX-512 BW/VL/DQ or AVX-NE-CONVERT); on plain AVX2 its
    fused bf16 ops raise, and the plain ops run instead."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


_HAS_POINTWISE_CONV = _has_pointwise_conv()
_HAS_ONEDNN_BF16 = _has_onednn_bf16()

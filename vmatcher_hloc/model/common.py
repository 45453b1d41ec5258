"""Helpers shared by the model parts."""

from __future__ import annotations

import importlib
import logging
from types import ModuleType
from typing import Any, Callable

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


def join_halves(a: Tensor, b: Tensor) -> Tensor:
    """``torch.cat([a, b])``; at inference a view, without copying, when ``a`` and ``b`` are the two
    consecutive halves of one dense tensor (what :func:`map_pair` returns), in any memory format."""
    if torch.is_grad_enabled() or a.dtype != b.dtype or a.shape[1:] != b.shape[1:] or a.stride() != b.stride():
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
    """A contiguous CPU tensor as (N, last dim) numpy rows without a copy, for the numba kernels; bf16 as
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


def _has_fused_conv() -> bool:
    try:
        return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
    except (AttributeError, RuntimeError):
        return False


_FUSED_CONV = _has_fused_conv()
_FUSED_LINEAR = _FUSED_CONV and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def _fused_dtype(x: Tensor) -> torch.dtype | None:
    """The dtype a fused oneDNN conv runs in here, or None where the plain ops must run (autograd, GPU)."""
    if not _FUSED_CONV or x.device.type != "cpu" or torch.is_grad_enabled():
        return None
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    return dtype if dtype in (torch.float32, torch.bfloat16) else None


def conv_act(conv: nn.Conv2d, x: Tensor, act: str = "relu", slope: float = 0.01) -> Tensor:
    """``act(conv(x))`` for ``act`` in relu / leaky_relu; one oneDNN kernel (conv with the activation as a
    post-op: the same values, one pass less over the output) at CPU inference, plain ops otherwise."""
    dtype = _fused_dtype(x)
    if dtype is not None and conv.padding_mode == "zeros":
        bias = conv.bias.to(dtype) if conv.bias is not None else None
        return torch.ops.mkldnn._convolution_pointwise(
            x.to(dtype), conv.weight.to(dtype), bias, conv.padding, conv.stride, conv.dilation, conv.groups,
            act, [slope] if act == "leaky_relu" else [], "")
    y = conv(x)
    return F.relu(y) if act == "relu" else F.leaky_relu(y, slope)


def conv_add(conv: nn.Conv2d, x: Tensor, other: Tensor) -> Tensor:
    """``conv(x) + other``; one oneDNN kernel (the sum as a post-op) at CPU inference."""
    dtype = _fused_dtype(x)
    if dtype is not None and conv.padding_mode == "zeros" and other.shape == (x.shape[0], conv.out_channels,
                                                                              *x.shape[2:]):
        bias = conv.bias.to(dtype) if conv.bias is not None else None
        return torch.ops.mkldnn._convolution_pointwise.binary(
            x.to(dtype), other.to(dtype), conv.weight.to(dtype), bias, conv.padding, conv.stride, conv.dilation,
            conv.groups, "add", None, None, [], None)
    return conv(x) + other


def conv_float_output(conv: nn.Conv2d, x: Tensor) -> Tensor:
    """``conv(x)`` with a float32 result at bf16 CPU inference, at the cost of two bf16 convs (the plain op
    elsewhere). oneDNN rounds a bf16 conv's output to bf16; the second conv adds ``-y_bf16`` in its float32
    accumulator (the sum post-op) and returns the rounding residual, so ``y_bf16 + residual`` is within
    ~1e-5 (relative) of the float32 conv on bf16 inputs. For the fine features, whose bf16 rounding moves
    stage-1 argmaxes (on AMX a bf16 3x3 conv ran 8.7x faster than float32, so two cost ~1/4 of one)."""
    if _fused_dtype(x) != torch.bfloat16 or conv.padding_mode != "zeros" or conv.bias is not None:
        return conv(x)
    args = (conv.padding, conv.stride, conv.dilation, conv.groups)
    xb, weight = x.to(torch.bfloat16), conv.weight.to(torch.bfloat16)
    rounded = torch.ops.mkldnn._convolution_pointwise(xb, weight, None, *args, "none", [], "")
    residual = torch.ops.mkldnn._convolution_pointwise.binary(xb, rounded.neg(), weight, None, *args, "add", None,
                                                              None, [], None)
    return rounded.float().add_(residual)


def linear_silu_gate(linear: nn.Linear, x: Tensor) -> Tensor | None:
    """``a * SiLU(g)`` with ``[a, g] = linear(x)`` (no bias) in two oneDNN kernels, the SiLU and the product
    as post-ops: ``linear_swish(x, W_g)``, then ``linear(x, W_a) * that``. bf16 CPU inference only (None
    elsewhere): torch's ``chunk`` + ``silu`` + ``mul`` on the strided halves are extra passes over the
    hidden activations (a (9600, 256) -> 1024 -> 256 gated MLP: 17.3 -> 4.7 ms in a micro-benchmark here,
    ~4-6% of the whole T forward)."""
    if not _FUSED_LINEAR or linear.bias is not None or _fused_dtype(x) != torch.bfloat16:
        return None
    hidden = linear.out_features // 2
    weight = linear.weight.to(torch.bfloat16)
    rows = x.to(torch.bfloat16).reshape(-1, x.shape[-1])
    gate = torch.ops.mkldnn._linear_pointwise(rows, weight[hidden:], None, "swish", [], "")
    out = torch.ops.mkldnn._linear_pointwise.binary(rows, gate, weight[:hidden], None, "mul")
    return out.reshape(*x.shape[:-1], hidden)


class OptionalKernels:
    """A compiled-kernel module (numba) imported on first use. When it cannot be imported, or one of its
    kernels fails, it is disabled for good with one warning and callers take their PyTorch path."""

    def __init__(self, module: str, purpose: str, fallback: str, logger: logging.Logger):
        self.name, self.purpose, self.fallback, self.logger = module, purpose, fallback, logger
        self.module: ModuleType | None = None
        self.failed = False

    def get(self) -> ModuleType | None:
        if self.failed:
            return None
        if self.module is None:
            try:
                self.module = importlib.import_module(self.name)
            except Exception as e:  # ImportError; a broken numba/llvmlite install can raise others
                self.disable(f"numba is not importable ({type(e).__name__}: {e})")
        return self.module

    def run(self, kernel: str, *args: Any, **kwargs: Any) -> bool:
        """``module.kernel(*args)``; False (and disabled) when the module is unavailable or the call fails."""
        module = self.get()
        if module is None:
            return False
        try:
            getattr(module, kernel)(*args, **kwargs)
        except Exception as e:  # typing / compilation / threading-layer errors
            self.disable(f"the numba kernel failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})")
            return False
        return True

    def disable(self, reason: str) -> None:
        if not self.failed:
            self.logger.warning("%s: %s; using %s instead", self.purpose, reason, self.fallback)
        self.failed, self.module = True, None

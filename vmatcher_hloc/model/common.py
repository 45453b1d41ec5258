"""Helpers shared by the model parts."""

from __future__ import annotations

from typing import Any, Callable

import torch

Tensor = torch.Tensor
GridSize = tuple[int, int]


def map_pair(fn: Callable[..., Any], args0: Tensor | tuple[Tensor, ...],
             args1: Tensor | tuple[Tensor, ...]) -> tuple[Any, Any]:
    """Apply ``fn`` to each image's argument(s), as one batch when all shapes agree.

    ``args0``/``args1`` are a tensor or a tuple of tensors (the arguments of ``fn`` for image 0 / 1).
    The output may be a tensor, a tuple or a dict of tensors; it is split back per image.
    """
    args0 = args0 if isinstance(args0, tuple) else (args0,)
    args1 = args1 if isinstance(args1, tuple) else (args1,)
    if any(a.shape != b.shape for a, b in zip(args0, args1)):
        return fn(*args0), fn(*args1)
    n = args0[0].shape[0]
    out = fn(*(torch.cat([a, b]) for a, b in zip(args0, args1)))
    if isinstance(out, torch.Tensor):
        return out[:n], out[n:]
    if isinstance(out, dict):
        return {k: v[:n] for k, v in out.items()}, {k: v[n:] for k, v in out.items()}
    return tuple(o[:n] for o in out), tuple(o[n:] for o in out)


def tokens_to_map(tokens: Tensor, hw: GridSize) -> Tensor:
    """(B, H*W, C) row-major tokens -> (B, C, H, W)."""
    b, _, c = tokens.shape
    return tokens.transpose(1, 2).reshape(b, c, hw[0], hw[1])


def map_to_tokens(feature_map: Tensor) -> Tensor:
    """(B, C, H, W) -> (B, H*W, C) row-major tokens."""
    return feature_map.flatten(2).transpose(1, 2)

"""Which autocast precision to run in: bf16 only where the CPU computes it natively."""
from __future__ import annotations

import logging

import torch

logger = logging.getLogger(__name__)

PRECISIONS = ("auto", "fp32", "bf16", "fp16")


def cpu_has_fast_bf16() -> bool:
    """True when this CPU computes bf16 natively (AVX512-BF16 or AMX), where bf16 autocast pays off.

    oneDNN also *accepts* bf16 on plain AVX-512 (``mkldnn._is_mkldnn_bf16_supported()`` is True there), but
    emulates it, slower than fp32, so only the native instruction sets count.
    """
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(precision: str, device: torch.device) -> str:
    """'auto' -> bf16 on a CPU with native bf16, fp16 on CUDA, else fp32; validates explicit choices."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        if device.type == "cuda":
            return "fp16"
        return "bf16" if device.type == "cpu" and cpu_has_fast_bf16() else "fp32"
    if precision == "fp16" and device.type != "cuda":
        raise ValueError("precision 'fp16' needs a CUDA device; use 'bf16' or 'fp32' on the CPU")
    if precision == "bf16" and device.type == "cpu" and not cpu_has_fast_bf16():
        logger.warning("bf16 requested, but this CPU has no native bf16 (AVX512-BF16 or AMX): oneDNN emulates "
                       "it and runs slower than fp32; precision='auto' picks fp32 here")
    return precision

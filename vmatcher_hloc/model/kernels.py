"""The model's optional compiled backends and the one switch that selects them.

Every backend has a PyTorch fallback with the same results (up to summation order), taken wherever the
backend does not apply: tensors on another device, autograd through a backend without a backward, the
backend's module not importable, one of its kernels failed (it is then disabled for good, with one
warning), or the switch set to ``"torch"``.

The switch (``mode``): ``"auto"`` (default) uses each backend where it applies; ``"torch"`` runs PyTorch
ops only. Set it with :func:`set_mode` or, for a block of code, ``with kernels.use("torch"): ...``.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import torch

from .common import needs_grad

logger = logging.getLogger(__name__)

MODES = ("auto", "torch")


@dataclass(frozen=True)
class Backend:
    name: str
    module: str  # imported on first use
    accelerates: str
    fallback: str
    device: str  # the device type of the tensors it runs on
    backward: bool  # whether it is differentiable (else it only applies where no input needs a gradient)


BACKENDS: dict[str, Backend] = {b.name: b for b in (
    Backend("scan", f"{__package__}._scan_numba", "selective scan (numba; float32 training too)",
            "the PyTorch 'chunked' scan", "cpu", backward=True),
    Backend("scan_cuda", "mamba_ssm.ops.selective_scan_interface", "selective scan (mamba_ssm CUDA kernel)",
            "the PyTorch 'chunked' scan", "cuda", backward=True),
    Backend("fine", f"{__package__}._fine_numba", "fine windows and stage-1 argmax (numba)",
            "the PyTorch path", "cpu", backward=False),
    Backend("coarse", f"{__package__}._coarse_numba", "full-mode coarse log-normalisers and candidates (numba)",
            "the PyTorch path", "cpu", backward=False),
    Backend("winograd", f"{__package__}._winograd_numba", "3x3 convolutions by Winograd F(4x4, 3x3) (numba "
            "transforms around PyTorch GEMMs)", "oneDNN's direct convolution", "cpu", backward=False),
    Backend("onednn", "torch", "conv + activation / + sum and the Mamba depthwise conv + SiLU as single oneDNN "
            "kernels (post-ops: one pass less over each output)", "separate PyTorch ops", "cpu", backward=False),
)}

_state: dict[str, Any] = {"mode": "auto", "modules": {}, "failed": set()}


def mode() -> str:
    return _state["mode"]


def set_mode(new: str) -> str:
    """Set the switch (one of :data:`MODES`); returns the previous mode."""
    if new not in MODES:
        raise ValueError(f"unknown kernels mode {new!r}; expected one of {MODES}")
    old, _state["mode"] = _state["mode"], new
    return old


@contextmanager
def use(new: str) -> Iterator[None]:
    """The switch set to ``new`` inside the ``with`` block."""
    old = set_mode(new)
    try:
        yield
    finally:
        set_mode(old)


def module(name: str) -> ModuleType | None:
    """Backend ``name``'s module, or None where the switch is "torch", it is not importable or it failed."""
    if _state["mode"] == "torch" or name in _state["failed"]:
        return None
    mod = _state["modules"].get(name)
    if mod is None:
        try:
            mod = _state["modules"][name] = importlib.import_module(BACKENDS[name].module)
        except Exception as e:  # ImportError; a broken numba / llvmlite / CUDA install can raise others
            disable(name, f"{BACKENDS[name].module} is not importable ({type(e).__name__}: {e})")
    return mod


def applies(name: str, *tensors: torch.Tensor | None) -> ModuleType | None:
    """Backend ``name``'s module if it applies to these input tensors (device, autograd, switch, import)."""
    backend = BACKENDS[name]
    if any(t is not None and t.device.type != backend.device for t in tensors):
        return None
    if not backend.backward and needs_grad(*tensors):
        return None
    return module(name)


def run(name: str, kernel: str, *args: Any, **kwargs: Any) -> bool:
    """``module(name).kernel(*args, **kwargs)``; False (and the backend disabled) where that is unavailable
    or the call fails."""
    mod = module(name)
    if mod is None:
        return False
    try:
        getattr(mod, kernel)(*args, **kwargs)
    except Exception as e:  # typing / compilation / threading-layer errors
        first_line = str(e).splitlines()[0] if str(e) else ""
        disable(name, f"the kernel {kernel} failed ({type(e).__name__}: {first_line})")
        return False
    return True


def disable(name: str, reason: str) -> None:
    if name not in _state["failed"]:
        backend = BACKENDS[name]
        logger.warning("%s: %s; using %s instead", backend.accelerates, reason, backend.fallback)
    _state["failed"].add(name)
    _state["modules"].pop(name, None)


def reset() -> None:
    """Forget failed and imported backends (the next use imports them again)."""
    _state["failed"].clear()
    _state["modules"].clear()

"""Read, check, load and write VMatcher weight files (no downloads here; see :mod:`vmatcher_hloc.weights`).

Accepted files (all read with ``torch.load(weights_only=True)`` on the CPU):

* the official Lightning checkpoint ``{'state_dict': {'matcher.<key>': tensor}, ...}`` (one leading
  ``matcher.`` is stripped, other Lightning entries such as ``optimizer_states`` are ignored);
* a bare state_dict ``{'<key>': tensor}``;
* our own format, written by :func:`save_state_dict`: the official layout (``'state_dict'`` with the
  ``matcher.`` prefix, so the reference loader accepts it too) plus a JSON-like ``'meta'`` dict.

Keys are the reference's unfused names (``backbone.block_N.layer.conv/bn.*``, ``vim_layers.N.model.*``,
``norm_i``/``norm_f``, ``fine_preprocess.*``). Floating tensors are returned
as float32 (the parity fixtures store float16; fp16 -> fp32 is exact).
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import re
import tempfile
import zipfile
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .config import allocate_layers
from .errors import CheckpointError
from .registry import get_model, variant_of

logger = logging.getLogger(__name__)

PREFIX = "matcher."
FORMAT = "vmatcher-hloc/1"  # value of meta['format'] in files written by save_state_dict


_BUFFER_SUFFIXES = ("running_mean", "running_var", "num_batches_tracked")
_VIM_KEY = re.compile(r"^vim_layers\.(\d+)\.")
_FUSED_KEY = re.compile(r"^backbone\.block_\d+\.layer\.(weight|bias)$")
_MAX_LISTED = 5


@dataclass
class Checkpoint:
    """What a weights file holds: the state_dict (bare keys, float32) and where it came from."""

    path: Path
    state: dict[str, torch.Tensor]
    meta: dict[str, Any] = field(default_factory=dict)
    kind: str = "bare"  # 'lightning' (official), 'vmatcher-hloc' (ours) or 'bare'
    top_level: list[str] = field(default_factory=list)  # keys of the file's top-level dict
    dtypes: dict[str, int] = field(default_factory=dict)  # stored dtype -> number of entries
    stubbed: list[str] = field(default_factory=list)  # pickled classes replaced by inert stubs


# ---------------------------------------------------------------------------------------------------
# reading


def _stub_class(full_name: str) -> type:
    """An inert stand-in for a pickled class/function (e.g. a Lightning hyper-parameter object).

    It accepts any constructor arguments and state and runs none of the original code, so an official
    checkpoint whose ``hyper_parameters`` hold arbitrary objects can still be read with ``weights_only``.
    """

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        return object.__new__(cls)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args

    def __setstate__(self, state: Any) -> None:
        self.state = state

    module, _, name = full_name.rpartition(".")
    return type(name or full_name, (), {"__new__": __new__, "__init__": __init__, "__setstate__": __setstate__,
                                         "__module__": f"stub:{module}", "__repr__": lambda s: f"<{full_name}>"})


def _torch_load(path: Path) -> tuple[Any, list[str]]:
    """``torch.load(weights_only=True)``; unknown pickled globals are replaced by inert stubs."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True), []
    except pickle.UnpicklingError as err:
        if "global" not in str(err).lower() and "allowlist" not in str(err).lower():
            raise
        try:
            unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(path)
        except Exception:
            raise err from None
        if not unsafe:
            raise
        blocked = sorted(n for n in unsafe if n.split(".")[0] in ("os", "sys", "posix", "nt"))
        if blocked:
            raise CheckpointError(f"{path}: refusing to read a checkpoint that pickles calls into the "
                                  f"operating system ({', '.join(blocked)})") from None
        stubs = [(_stub_class(name), name) for name in unsafe]
        logger.debug("%s: replacing pickled globals by stubs: %s", path, unsafe)
        with torch.serialization.safe_globals(stubs):
            return torch.load(path, map_location="cpu", weights_only=True), sorted(unsafe)


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read any accepted weights file; raise :class:`CheckpointError` naming the file when it is not one."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint file not found")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: checkpoint file is empty")
    try:
        obj, stubbed = _torch_load(path)
    except CheckpointError:
        raise
    except Exception as err:  # torch raises many types for corrupt or foreign files
        with open(path, "rb") as fd:
            head = fd.read(64).lstrip().lower()
        if head.startswith((b"<!doctype html", b"<html")):
            hint = "it is an HTML page (a failed download?)"
        elif zipfile.is_zipfile(path) or head[:1] == b"\x80":
            hint = f"corrupt or unsupported torch file ({type(err).__name__}: {str(err).splitlines()[0][:200]})"
        else:
            hint = "not a PyTorch checkpoint"
        raise CheckpointError(f"{path}: cannot read checkpoint: {hint}") from None

    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path}: not a checkpoint: expected a dict, found {type(obj).__name__}")
    top_level = [str(k) for k in obj.keys()]
    meta: dict[str, Any] = {}
    if "state_dict" in obj:
        raw = obj["state_dict"]
        if not isinstance(raw, Mapping):
            raise CheckpointError(f"{path}: 'state_dict' is a {type(raw).__name__}, not a dict of tensors")
        meta = dict(obj["meta"]) if isinstance(obj.get("meta"), Mapping) else {}
        kind = "vmatcher-hloc" if meta.get("format", "").startswith("vmatcher-hloc") else "lightning"
    else:
        raw, kind = obj, "bare"

    state: dict[str, torch.Tensor] = {}
    dtypes: Counter[str] = Counter()
    skipped = []
    for key, value in raw.items():
        if not isinstance(value, torch.Tensor):
            skipped.append(str(key))
            continue
        key = str(key)
        key = key[len(PREFIX):] if key.startswith(PREFIX) else key
        dtypes[str(value.dtype).removeprefix("torch.")] += 1
        state[key] = value.float() if value.is_floating_point() else value
    if not state:
        found = ", ".join(top_level[:8]) or "nothing"
        raise CheckpointError(f"{path}: no tensors found (top-level keys: {found})")
    if skipped:
        logger.debug("%s: ignoring %d non-tensor entries, e.g. %s", path, len(skipped), skipped[:3])
    return Checkpoint(path, state, meta, kind, top_level, dict(dtypes), stubbed)


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The state_dict of a weights file with bare (unprefixed) keys and float32 floating tensors."""
    return read_checkpoint(path).state


# ---------------------------------------------------------------------------------------------------
# layout


def count_parameters(state: Mapping[str, torch.Tensor]) -> int:
    """Learned parameters (BN running statistics and ``num_batches_tracked`` excluded, as the paper counts)."""
    return sum(t.numel() for k, t in state.items() if not k.endswith(_BUFFER_SUFFIXES))


@dataclass
class StateInfo:
    num_layers: int
    bidirectional: bool
    bn_fused: bool
    variant: str | None  # preset name, None when the layout is none of the presets

    def describe(self) -> str:
        name = self.variant or "an unknown VMatcher layout"
        fused = ", BN-fused backbone" if self.bn_fused else ""
        return f"{name} ({self.num_layers} layers{', bidirectional' if self.bidirectional else ''}{fused})"


def _block_kind(keys: set[str]) -> str:
    if "model.A_log" in keys:
        return "mamba"
    if "model.fc1.weight" in keys:
        return "mlp"
    if "model.in_proj.weight" in keys:
        return "attention"
    return "?"


def inspect_state(state: Mapping[str, torch.Tensor]) -> StateInfo:
    """Layer count, Bi flag and backbone fusion of a state_dict, without raising."""
    blocks: dict[int, set[str]] = {}
    for key in state:
        m = _VIM_KEY.match(key)
        if m:
            blocks.setdefault(int(m.group(1)), set()).add(key[m.end():])
    num_layers = max(blocks) + 1 if blocks else 0
    bidirectional = any(k.endswith(".A_log_b") for k in state)
    bn_fused = any(_FUSED_KEY.match(k) for k in state)
    spec = variant_of(num_layers, bidirectional)
    variant = spec.name if spec is not None else None
    if variant is not None:
        expected = ["mamba" if k.startswith("mamba") else "attention" if k in ("self", "cross") else k
                    for k in allocate_layers(num_layers)]
        found = [_block_kind(blocks.get(i, set())) for i in range(num_layers)]
        if found != expected or not any(k.startswith("backbone.") for k in state):
            variant = None
    return StateInfo(num_layers, bidirectional, bn_fused, variant)


def detect_variant(state: Mapping[str, torch.Tensor]) -> str:
    """The preset name ('vmatcher-b', 'vmatcher-t', 'vmatcher-b-bi', 'vmatcher-t-bi') of a state_dict."""
    info = inspect_state(state)
    if info.variant is None:
        prefixes = sorted({k.split(".")[0] for k in state})
        found = ", ".join(prefixes[:8]) + (", ..." if len(prefixes) > 8 else "")
        if info.num_layers == 0:
            what = f"no vim_layers.* keys; {len(state)} entries with top-level names: {found}"
        else:
            what = f"{info.num_layers} vim_layers (a preset has 14 or 24 in the paper's layer pattern)"
        raise CheckpointError(f"not a VMatcher checkpoint layout: {what}")
    return info.variant


# ---------------------------------------------------------------------------------------------------
# loading


def _listed(keys: list[str]) -> str:
    shown = ", ".join(keys[:_MAX_LISTED])
    return shown + (f", ... (+{len(keys) - _MAX_LISTED})" if len(keys) > _MAX_LISTED else "")


def load_weights(net: torch.nn.Module, state: Mapping[str, torch.Tensor] | str | os.PathLike,
                 source: str | None = None) -> None:
    """Strictly load ``state`` (a state_dict or a file) into ``net``; on any mismatch raise one clear error.

    The message names the source, the checkpoint's and the model's variants when they differ, and the
    first few missing, unexpected and mis-shaped keys with their counts.
    """
    if not isinstance(state, Mapping):
        source = source or str(state)
        state = read_state_dict(state)
    source = source or "state_dict"
    state = {k[len(PREFIX):] if k.startswith(PREFIX) else k: v for k, v in state.items()}
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    mis_shaped = [f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in own
                  if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if not (missing or unexpected or mis_shaped):
        try:
            net.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise CheckpointError(f"{source}: cannot load weights: {str(err).splitlines()[0]}") from None
        return

    parts = [f"{source}: checkpoint does not fit the model"]
    ckpt_info, net_info = inspect_state(state), inspect_state(own)
    if (ckpt_info.num_layers, ckpt_info.bidirectional) != (net_info.num_layers, net_info.bidirectional):
        parts.append(f"checkpoint is {ckpt_info.describe()} but the model is {net_info.describe()}"
                     + (f" (load it with variant={get_model(ckpt_info.variant).variant!r}, or leave the variant "
                        "unset to detect it)" if ckpt_info.variant else ""))
    if ckpt_info.bn_fused and not net_info.bn_fused:
        parts.append("checkpoint was saved after BN fusion (backbone.block_N.layer.weight/bias); save the "
                     "weights before fusing (vmatcher_hloc.checkpoint.save_state_dict) or use the unfused file")
    elif net_info.bn_fused and not ckpt_info.bn_fused:
        parts.append("the model's backbone is already BN-fused; load the weights before fusing")
    if missing:
        parts.append(f"{len(missing)} missing keys: {_listed(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected keys: {_listed(unexpected)}")
    if mis_shaped:
        parts.append(f"{len(mis_shaped)} keys with another shape (checkpoint vs model): {_listed(mis_shaped)}")
    raise CheckpointError("; ".join(parts))


# ---------------------------------------------------------------------------------------------------
# writing


def save_state_dict(net_or_state: torch.nn.Module | Mapping[str, torch.Tensor], path: str | os.PathLike,
                    meta: Mapping[str, Any] | None = None, dtype: torch.dtype | None = None) -> Path:
    """Write ``{'state_dict': {'matcher.<key>': tensor}, 'meta': {...}}`` atomically; return the path.

    The official loader accepts the file as is (it only reads ``'state_dict'``). ``dtype`` (e.g.
    ``torch.float16``) converts floating tensors to save space; ``meta`` must be JSON-serialisable so the
    file stays readable with ``weights_only=True``. A BN-fused backbone is refused: its keys would not
    load into the reference model.
    """
    state = net_or_state.state_dict() if isinstance(net_or_state, torch.nn.Module) else dict(net_or_state)
    state = {k[len(PREFIX):] if k.startswith(PREFIX) else k: v for k, v in state.items()}
    info = inspect_state(state)
    if info.bn_fused:
        raise CheckpointError(f"{path}: refusing to save a BN-fused backbone; save before fusing")
    meta = dict(meta or {})
    meta.setdefault("format", FORMAT)
    meta.setdefault("variant", info.variant)
    try:
        meta = json.loads(json.dumps(meta))
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: meta must be JSON-serialisable: {err}") from None
    out = {}
    for key, value in state.items():
        value = value.detach().cpu()
        if dtype is not None and value.is_floating_point():
            value = value.to(dtype)
        out[PREFIX + key] = value.contiguous().clone()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    os.close(fd)
    try:
        torch.save({"state_dict": out, "meta": meta}, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path

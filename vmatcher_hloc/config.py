"""VMatcher configuration: one dataclass tree, named presets, name-based overrides.

Field names follow the upstream dataclasses so that a value from the paper or the reference code can be
looked up by name. Nothing derived is stored: derived
quantities (d_inner, dt_rank, layer pattern, ...) are properties computed from the current values.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any

from .registry import get_model

LAYER_TYPES = ("mamba_v", "mamba_v_s", "mlp", "self", "cross")


@dataclass
class BackboneConfig:
    block_dims: tuple[int, int, int] = (64, 128, 256)
    resolution_ratio: int = 8  # coarse stride; fine stride is 1


@dataclass
class MambaConfig:
    num_layers: int = 24
    d_model: int = 256
    d_state: int = 16
    d_conv: int = 3
    expand: int = 1
    dt_rank_value: int | None = None  # None = "auto" = ceil(d_model / 16)
    att_ratio: float = 0.17
    mlp_ratio: float = 0.40
    mlp_expand: int = 2
    cross_only: bool = False
    switch: bool = True
    bidirectional: bool = False
    divide_output: bool = False
    norm_eps: float = 1e-5
    residual_in_fp32: bool = True
    # initialisation only (training from scratch)
    dt_min: float = 1e-3
    dt_max: float = 1e-1
    dt_init_floor: float = 1e-4

    @property
    def d_inner(self) -> int:
        return self.expand * self.d_model

    @property
    def dt_rank(self) -> int:
        return self.dt_rank_value if self.dt_rank_value is not None else math.ceil(self.d_model / 16)

    @property
    def layer_pattern(self) -> list[str]:
        return allocate_layers(self.num_layers, self.att_ratio, self.mlp_ratio, self.cross_only, self.switch)


@dataclass
class AttentionConfig:
    num_heads: int = 8
    rotary_emb_base: float = 10000.0
    down_scale: int = 4


@dataclass
class CoarseMatchingConfig:
    thr: float = 0.1
    border_rm: int = 2
    dsmax_temperature: float = 0.1
    skip_softmax: bool = False  # Opt: threshold the logits instead of the dual softmax
    fp16matmul: bool = False  # Opt: similarity under the ambient autocast (fp16 / bf16)
    train_coarse_percent: float = 0.3
    train_pad_num_gt_min: int = 200


@dataclass
class FineMatchingConfig:
    fine_window_size: int = 8
    local_regress_temperature: float = 10.0
    local_regress_slicedim: int = 8
    # sub-pixel step for image 1: "reference" = the reference's 3x3 soft-argmax of stage 2 (parity default);
    # "softargmax" = a 3x3 soft-argmax of the stage-1 logits centred on the stage-1 match, at the same
    # temperature as stage 2 (no parameters)
    subpixel: str = "reference"


@dataclass
class VMatcherConfig:
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    mamba: MambaConfig = field(default_factory=MambaConfig)
    attention: AttentionConfig = field(default_factory=AttentionConfig)
    coarse: CoarseMatchingConfig = field(default_factory=CoarseMatchingConfig)
    fine: FineMatchingConfig = field(default_factory=FineMatchingConfig)
    replace_nan: bool = True

    def replace(self, **overrides: Any) -> "VMatcherConfig":
        """Return a copy with fields set by their (unique) name, e.g. ``thr=0.0, num_layers=14``."""
        cfg = dataclasses.replace(
            self, **{f.name: dataclasses.replace(getattr(self, f.name)) for f in fields(self)
                     if dataclasses.is_dataclass(getattr(self, f.name))})
        index = _field_index(cfg)
        for name, value in overrides.items():
            if name not in index:
                raise ValueError(f"unknown VMatcher config field {name!r}; known: {', '.join(sorted(index))}")
            setattr(index[name], name, value)
        return cfg

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _field_index(cfg: VMatcherConfig) -> dict[str, Any]:
    """Map every leaf field name to the (sub)config object that holds it; names are unique by design."""
    index: dict[str, Any] = {}
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            for sub in fields(value):
                assert sub.name not in index, f"duplicate config field name {sub.name}"
                index[sub.name] = value
        else:
            index[f.name] = cfg
    return index


def allocate_layers(num_layers: int, att_ratio: float = 0.17, mlp_ratio: float = 0.40,
                    cross_only: bool = False, switch: bool = True) -> list[str]:
    """Upstream ``allocate_auto``: spread attention, then MLP blocks evenly among Mamba blocks."""
    pattern = ["mamba_v"] * num_layers
    n_att = round(att_ratio * num_layers)
    n_mamba = num_layers - n_att
    if n_att > 0:
        spacing = n_mamba / (n_att + 1)
        x, next_kind = spacing, "self"
        for layer in range(num_layers):
            if x < 0.5:
                pattern[layer] = "cross" if cross_only else next_kind
                next_kind = "cross" if next_kind == "self" else "self"
                x += spacing
            else:
                x -= 1
    n_mlp = round(mlp_ratio * num_layers)
    if n_mlp > 0:
        n_mamba -= n_mlp
        spacing = n_mamba / n_mlp
        x = spacing
        for layer in range(num_layers):
            if pattern[layer] != "mamba_v":
                continue
            if x < 0.5:
                pattern[layer] = "mlp"
                x += spacing
            else:
                x -= 1
    if switch:
        mamba_slots = [i for i, kind in enumerate(pattern) if kind == "mamba_v"]
        for i in mamba_slots[1::2]:
            pattern[i] = "mamba_v_s"
    return pattern


#: Opt mode: same weights, coarse logits thresholded instead of the dual softmax, similarity under autocast.
OPT_OVERRIDES: dict[str, Any] = dict(skip_softmax=True, fp16matmul=True, thr=10.0)


def get_config(variant: str = "T", opt: bool = False, **overrides: Any) -> VMatcherConfig:
    """The config of a registry variant (``"T"`` or ``"vmatcher-t"``); ``opt`` switches coarse matching to
    the Opt variant; ``overrides`` set fields by name."""
    settings = dict(get_model(variant).preset)
    if opt:
        settings.update(OPT_OVERRIDES)
    settings.update(overrides)
    return VMatcherConfig().replace(**settings)

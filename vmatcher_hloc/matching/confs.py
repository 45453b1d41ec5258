"""Dense-matching confs with hloc's keys (``output``, ``model``, ``preprocessing``, ``max_error``, ``cell_size``).

One conf per use, as hloc's LoFTR confs; the model is chosen by editing the conf's ``model`` dict, as hloc
users do (``conf["model"]["variant"] = "T"``):

| conf                  | resize_max | max_error | cell_size | for                                    |
|-----------------------|-----------:|----------:|----------:|----------------------------------------|
| `vmatcher`            | 1024       | 1         | 1         | hloc's `loftr` analogue                |
| `vmatcher_mapping`    | 1024       | 2         | 2         | `vmatcher-hloc map` (folder -> model)  |
| `vmatcher_aachen`     | 1184       | 2         | 8         | Aachen v1.1 and other city-scale maps  |
| `vmatcher_superpoint` | 1184       | 4         | 4         | anchoring on SuperPoint keypoints      |
| `vmatcher_inloc`      | 800        | 2         | 8         | InLoc                                  |

Merging parameters follow hloc's LoFTR confs, except ``vmatcher_mapping``: merging matches within 2 px into
one keypoint (instead of 1) gives longer tracks and more registered images on wide-baseline photo collections
(docs/BENCHMARKS.md, "Mapping"). ``vmatcher_superpoint`` has its own output name (hloc's
``loftr_superpoint`` reuses ``loftr_aachen``'s, so the two overwrite each other's files).

Older names with a model suffix (``vmatcher_aachen-t``, ``-opt``, ``-t-opt``, ``-b``, ``-b-opt``) remain as
aliases: the base conf with that variant / Opt, and an output name of their own.
"""

from __future__ import annotations

import copy
from typing import Any

from ..registry import DEFAULT_VARIANT, DEFAULT_WEIGHTS

#: the ``model`` dict of every conf; each key is a knob a user may edit
DEFAULT_MODEL_CONF: dict[str, Any] = {
    "name": "vmatcher",
    "variant": DEFAULT_VARIANT,     # "B" | "T" | "B-Bi" | "T-Bi" (vmatcher_hloc.registry)
    "weights": DEFAULT_WEIGHTS,     # "official" (download + cache) | "shipped" | a checkpoint path | "random"
    "opt": False,                   # Opt coarse matching: thresholded logits instead of the dual softmax
    "match_threshold": None,        # coarse threshold; None: the model's (0.1 probability, 10 logits in Opt)
    "max_num_matches": None,        # keep the top-scoring matches per pair; None: all
    "border_rm": None,              # coarse cells removed at the border; None: the model's (2)
    "subpixel": None,               # None: what the weights record; "reference" | "softargmax"
    "precision": "auto",            # "auto" | "fp32" | "bf16" | "fp16" (vmatcher_hloc.precision)
    "device": "auto",               # "auto" | "cpu" | "cuda" | ...
    "rotations": None,              # rotation search, e.g. [0, 90, 180, 270]: image1 also matched turned by each
                                    # angle (quarter turns exact, others resampled), the turn with most RANSAC
                                    # inliers kept; costs one forward per angle. None: off
    "backbone_cache_mb": 1024,      # keep recent images' backbone outputs (CPU; ~90 MB per 1024 px image):
                                    # each image is in many pairs. Same results; 0: off
}

_BASE = {
    "vmatcher": dict(resize_max=1024, max_error=1, cell_size=1),
    "vmatcher_mapping": dict(resize_max=1024, max_error=2, cell_size=2),
    "vmatcher_aachen": dict(resize_max=1184, max_error=2, cell_size=8),
    "vmatcher_superpoint": dict(resize_max=1184, max_error=4, cell_size=4),
    "vmatcher_inloc": dict(resize_max=800, max_error=2, cell_size=8),
}
CONF_NAMES = list(_BASE)

_ALIASES = {"-b": ("B", False), "-t": ("T", False), "-opt": ("B", True), "-b-opt": ("B", True),
            "-t-opt": ("T", True)}


def make_conf(base: str, output: str | None = None, **model: Any) -> dict[str, Any]:
    """A dense conf: base conf ``base`` with ``model`` keys set (e.g. ``variant="T", opt=True``)."""
    if base not in _BASE:
        raise ValueError(f"unknown base conf {base!r}; choose one of {', '.join(_BASE)}")
    unknown = sorted(set(model) - set(DEFAULT_MODEL_CONF))
    if unknown:
        raise ValueError(f"unknown model keys {unknown}; known: {', '.join(DEFAULT_MODEL_CONF)}")
    b = _BASE[base]
    return {
        "output": output or f"matches-{base}",
        "model": {**DEFAULT_MODEL_CONF, **model},
        "preprocessing": {"grayscale": True, "resize_max": b["resize_max"], "dfactor": 8},
        "max_error": b["max_error"],
        "cell_size": b["cell_size"],
    }


confs: dict[str, dict[str, Any]] = {name: make_conf(name) for name in _BASE}
confs.update({f"{base}{suffix}": make_conf(base, f"matches-{base}{suffix}", variant=variant, opt=opt)
              for base in _BASE if base != "vmatcher_mapping" for suffix, (variant, opt) in _ALIASES.items()})


def get_conf(name: str) -> dict[str, Any]:
    """A deep copy of a named conf (so callers may edit it)."""
    if name not in confs:
        raise ValueError(f"unknown dense conf {name!r}; choose one of {', '.join(CONF_NAMES)} "
                         f"(or a legacy alias such as vmatcher_aachen-t-opt)")
    return copy.deepcopy(confs[name])

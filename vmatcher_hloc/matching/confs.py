"""Dense-matching confs with hloc's keys (``output``, ``model``, ``preprocessing``, ``max_error``, ``cell_size``).

Base confs (spec §2; merging parameters follow hloc's LoFTR confs, resize values follow the VMatcher paper's
localization setup):

| conf                  | output                        | resize_max | max_error | cell_size | for                |
|-----------------------|-------------------------------|-----------:|----------:|----------:|--------------------|
| `vmatcher`            | `matches-vmatcher`            | 1024       | 1         | 1         | small scenes       |
| `vmatcher_aachen`     | `matches-vmatcher_aachen`     | 1184       | 2         | 8         | Aachen v1.1        |
| `vmatcher_superpoint` | `matches-vmatcher_superpoint` | 1184       | 4         | 4         | SuperPoint anchors |
| `vmatcher_inloc`      | `matches-vmatcher_inloc`      | 800        | 2         | 8         | InLoc              |

Every base conf uses VMatcher-B (``weights: "B"``). Model choices are suffixes: ``-b`` (same as the base), ``-t``
(VMatcher-T), ``-opt`` (Opt matching: thresholded logits), ``-b-opt``, ``-t-opt``; e.g. ``vmatcher_aachen-t-opt``.
Each choice has its own ``output`` (``matches-vmatcher_aachen-t-opt``) so files of different models never mix.
Project decision: ``vmatcher_superpoint`` has its own output name (hloc's ``loftr_superpoint`` reuses
``loftr_aachen``'s, so the two overwrite each other's files).

``model`` keys: ``name`` ("vmatcher"), ``weights`` ("B"/"T": variant, file from ``checkpoint``: None = shipped
default (random weights with a warning until trained weights ship), "official" = official download, or a path),
``opt``, ``match_threshold`` (coarse threshold, None = model default), ``max_num_matches``, ``border_rm``,
``precision`` ("fp32"; "auto" for Opt confs), ``device`` ("auto").
"""

from __future__ import annotations

import copy
from typing import Any, Dict

_BASE = {
    "vmatcher": dict(resize_max=1024, max_error=1, cell_size=1),
    "vmatcher_aachen": dict(resize_max=1184, max_error=2, cell_size=8),
    "vmatcher_superpoint": dict(resize_max=1184, max_error=4, cell_size=4),
    "vmatcher_inloc": dict(resize_max=800, max_error=2, cell_size=8),
}

_CHOICES = {"": ("B", False), "-b": ("B", False), "-t": ("T", False), "-opt": ("B", True),
            "-b-opt": ("B", True), "-t-opt": ("T", True)}


def make_conf(base: str, weights: str = "B", opt: bool = False, **model: Any) -> Dict[str, Any]:
    """A dense conf for a base conf name and a model choice."""
    b = _BASE[base]
    suffix = {("B", False): "", ("T", False): "-t", ("B", True): "-opt", ("T", True): "-t-opt"}.get((weights, opt), "")
    return {
        "output": f"matches-{base}{suffix}",
        "model": {"name": "vmatcher", "weights": weights, "opt": opt, "precision": "auto" if opt else "fp32",
                  **model},
        "preprocessing": {"grayscale": True, "resize_max": b["resize_max"], "dfactor": 8},
        "max_error": b["max_error"],
        "cell_size": b["cell_size"],
    }


confs: Dict[str, Dict[str, Any]] = {f"{base}{choice}": make_conf(base, *_CHOICES[choice])
                                    for base in _BASE for choice in _CHOICES}


def get_conf(name: str) -> Dict[str, Any]:
    """A deep copy of a named conf (so callers may edit it)."""
    if name not in confs:
        raise ValueError(f"unknown dense conf {name!r}; choose one of {', '.join(confs)}")
    return copy.deepcopy(confs[name])

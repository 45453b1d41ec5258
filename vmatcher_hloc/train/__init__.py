"""Training VMatcher: ground truth (homography / depth), losses, datasets, trainer, weight export.

CLI::

    vmatcher-hloc train --config configs/train_homography_t.yaml [--data PHOTOS] [--run-dir DIR]
        [--resume CKPT] [--set optim.lr=2e-4]
    vmatcher-hloc train export CKPT OUT.pt      # fp16 state_dict, official keys, with a meta record
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

logger = logging.getLogger(__name__)


def export_weights(ckpt_path: str | Path, out_path: str | Path, dtype: str = "float16") -> Path:
    """Training checkpoint -> shippable weights (``save_state_dict``: ``matcher.`` keys + ``meta``)."""
    import torch

    from ..checkpoint import save_state_dict
    from ..errors import CheckpointError

    try:
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError) as err:
        raise CheckpointError(f"cannot read training checkpoint {ckpt_path}: {err}") from None
    if "state_dict" not in ckpt:
        raise CheckpointError(f"{ckpt_path}: no 'state_dict' entry; not a training checkpoint")
    info = ckpt.get("vmatcher_hloc", {})
    cfg = info.get("config", {})
    meta = {"source": "vmatcher-hloc training", "model": cfg.get("model"), "global_step": ckpt.get("global_step"),
            "samples": info.get("samples"), "wall_hours": round(float(info.get("wall_seconds", 0)) / 3600, 3),
            "data": cfg.get("data", {}), "optim": cfg.get("optim", {}), "precision": cfg.get("precision"),
            "val": info.get("val"),
            # how the weights were trained to refine sub-pixel; load_model applies it unless told otherwise
            "subpixel": (cfg.get("model_overrides") or {}).get("subpixel", "reference")}
    meta = json.loads(json.dumps(meta, default=str))
    return save_state_dict(ckpt["state_dict"], out_path, meta=meta, dtype=getattr(torch, dtype))

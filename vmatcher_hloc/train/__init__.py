"""Training VMatcher: ground truth (homography / depth), losses, datasets, trainer, weight export.

CLI::

    vmatcher-hloc train --config configs/train_homography_t.yaml [--data PHOTOS] [--run-dir DIR]
        [--resume CKPT] [--set optim.lr=2e-4]
    vmatcher-hloc train export CKPT OUT.pt      # fp16 state_dict, official keys, with a meta record
    vmatcher-hloc train average A.pt B.pt [...] OUT.pt   # uniform average of weights files of one variant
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


def average_weights(paths: list[str | Path], out_path: str | Path, dtype: str = "float16") -> Path:
    """The uniform average of weights files (``train export`` outputs, official files) of one variant and one
    sub-pixel mode, in float64 before rounding to ``dtype``; ``meta`` names the sources and keeps the first
    file's training record. BN running statistics are averaged like every other tensor."""
    import torch

    from ..checkpoint import read_checkpoint, save_state_dict
    from ..errors import CheckpointError

    if len(paths) < 2:
        raise CheckpointError("average needs at least two weights files")
    checkpoints = [read_checkpoint(path) for path in paths]
    first = checkpoints[0]
    modes = {str(c.meta.get("subpixel", "reference")) for c in checkpoints}
    if len(modes) > 1:
        raise CheckpointError(f"cannot average weights trained for different sub-pixel modes {sorted(modes)}: "
                              + ", ".join(f"{c.path} ({c.meta.get('subpixel', 'reference')})" for c in checkpoints))
    for c in checkpoints[1:]:
        if set(c.state) != set(first.state):
            missing = sorted(set(first.state) ^ set(c.state))[:5]
            raise CheckpointError(f"{c.path}: keys differ from {first.path} (e.g. {missing}); not the same variant")
        for key, value in c.state.items():
            if value.shape != first.state[key].shape:
                raise CheckpointError(f"{c.path}: {key} has shape {tuple(value.shape)}, "
                                      f"{first.path} {tuple(first.state[key].shape)}")
    state = {}
    for key, value in first.state.items():
        if value.is_floating_point():
            state[key] = sum(c.state[key].double() for c in checkpoints) / len(checkpoints)
        else:
            state[key] = value  # integer buffers (BN's num_batches_tracked): the first file's
    meta = {k: v for k, v in first.meta.items() if k not in ("format", "variant")}
    meta.update(source="vmatcher-hloc average", averaged=[str(path) for path in paths],
                subpixel=modes.pop())
    return save_state_dict(state, out_path, meta=meta, dtype=getattr(torch, dtype))


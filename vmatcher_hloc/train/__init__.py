"""Training VMatcher: ground truth (homography / depth), losses, datasets, trainer, weight export.

CLI::

    vmatcher-hloc train --config configs/train_homography_t.yaml [--resume CKPT] [--set optim.lr=2e-4]
    vmatcher-hloc train export CKPT OUT.pt      # fp16 state_dict, official keys, with a meta record
"""

from __future__ import annotations

import argparse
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


def _run(args: argparse.Namespace) -> int:
    if args.action == "export":
        if len(args.paths) != 2:
            raise ValueError("usage: vmatcher-hloc train export CKPT OUT")
        out = export_weights(args.paths[0], args.paths[1], args.dtype)
        print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
        return 0
    if args.paths:
        raise ValueError(f"unexpected arguments {args.paths}; did you mean 'train export CKPT OUT'?")
    if args.config is None:
        raise ValueError("train needs --config CONFIG.yaml")
    from .trainer import Trainer, load_config

    cfg = load_config(args.config, args.set)
    trainer = Trainer(cfg, args.config)
    if args.resume:
        trainer.resume(args.resume)
    trainer.run()
    return 0


def add_subcommands(subparsers) -> None:
    p = subparsers.add_parser("train", help="train VMatcher, or export trained weights",
                              description="Train VMatcher from a YAML config (resumable), or export a "
                                          "training checkpoint as shippable fp16 weights:\n"
                                          "  vmatcher-hloc train --config CONFIG [--resume CKPT]\n"
                                          "  vmatcher-hloc train export CKPT OUT.pt",
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", nargs="?", choices=["run", "export"], default="run")
    p.add_argument("paths", nargs="*", help="export: CKPT OUT")
    p.add_argument("--config", help="training YAML config (configs/train_*.yaml)")
    p.add_argument("--resume", help="continue from this checkpoint (weights, optimizer, counters)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config entry, e.g. optim.total_steps=40000 (repeatable)")
    p.add_argument("--dtype", default="float16", choices=["float16", "float32"], help="export precision")
    p.set_defaults(func=_run)

"""Training loop: AdamW, warm-up + cosine decay, gradient accumulation, autocast, timed checkpoints with
resume, periodic homography validation, CSV/JSON logs.

Checkpoints are Lightning-like: ``state_dict`` holds the official keys with the ``matcher.`` prefix (the
reference loader accepts the file as is); ``optimizer_states``, ``global_step`` and a ``vmatcher_hloc``
dict (config, sample counter, wall time, RNG states) make the run resumable.

Relative paths in a config (``run_dir``, ``data.sources``, ``data.megadepth``) are resolved against the
parent of the config file's folder (the repository root for ``configs/*.yaml``), or against the current
directory when there is no config file. ``vmatcher-hloc train --data DIR --run-dir DIR`` sets them from the
command line (:func:`use_photo_folders`).
"""

from __future__ import annotations

import copy
import csv
import json
import logging
import math
import os
import signal
import time
import typing
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate

from ..config import get_config
from ..errors import VMatcherError
from ..precision import resolve_precision
from .datasets import HomographyConfig, HomographyDataset, load_sources, rotate_view1
from .evaluation import corner_error, estimate_homography, pose_auc
from .forward import convs_in_fp32, training_forward
from .losses import LossConfig, total_loss

logger = logging.getLogger(__name__)
PREFIX = "matcher."


DATA_KINDS = ("homography", "megadepth", "mixed")


class TrainConfigError(VMatcherError):
    """A training config file is unreadable or has unknown / ill-typed entries."""


@dataclass
class DataConfig:
    kind: str = "homography"
    # photo folders or files (relative paths: see the module docstring) and ``skimage:<name>`` / ``skimage:all``
    sources: list[str] = field(default_factory=lambda: ["data", "skimage:all"])
    holdout: list[str] = field(default_factory=list)  # substrings of source names kept for validation only
    exclude: list[str] = field(default_factory=list)  # substrings of source names never used
    max_side: int = 1024
    homography: dict[str, Any] = field(default_factory=dict)  # HomographyConfig fields
    val_homography: dict[str, Any] = field(default_factory=dict)  # overrides for validation pairs
    val_pairs: int = 64
    val_seed: int = 12345
    epoch_length: int = 100000
    # kind 'megadepth': {root: DIR, npz: [scene.npz or a folder of them], min_overlap_score, img_resize,
    # depth_pad, symmetric (also serve each pair swapped), max_angle (turn the second view up to this many
    # degrees about its optical axis; 0 = off)}; validation still uses homographies of the held-out
    # ``sources`` (if any)
    megadepth: dict[str, Any] = field(default_factory=dict)
    # kind 'mixed': depth pairs of ``megadepth`` plus homography pairs of the training ``sources``; this share
    # of batches are homography pairs (keeps planar accuracy while the depth pairs teach 3-D parallax)
    homography_fraction: float = 0.3


def use_photo_folders(data: DataConfig, folders: Sequence[str | os.PathLike]) -> None:
    """Replace the folders and files of ``data.sources`` by ``folders`` (made absolute against the current
    directory); the ``skimage:`` entries stay. What ``--data DIR`` does."""
    data.sources = [str(Path(f).resolve()) for f in folders] + [str(s) for s in data.sources
                                                                if str(s).startswith("skimage:")]


class RandomPairs(torch.utils.data.Dataset):
    """Sample ``i`` of an epoch = a seeded random pair of ``base`` (with replacement), for resumable runs;
    with ``max_angle`` > 0 its second view is turned by a uniform angle in [-max_angle, max_angle] degrees
    about the optical axis (depth pairs only)."""

    def __init__(self, base: torch.utils.data.Dataset, length: int, seed: int, max_angle: float = 0.0):
        self.base, self.length, self.seed, self.epoch = base, length, seed, 0
        self.max_angle = max_angle

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, idx])
        sample = self.base[int(rng.integers(len(self.base)))]
        if self.max_angle > 0:
            sample = rotate_view1(sample, rng.uniform(-self.max_angle, self.max_angle))
        return sample


def megadepth_dataset(md: dict[str, Any], base: Path) -> torch.utils.data.ConcatDataset:
    """ConcatDataset of MegaDepth scenes from ``md`` (see ``DataConfig.megadepth``)."""
    from .datasets import MegaDepthDataset

    if "root" not in md or "npz" not in md:
        raise TrainConfigError("data.megadepth needs 'root' and 'npz' (scene-info files or folders)")
    resolve = lambda p: Path(p) if Path(p).is_absolute() else base / p  # noqa: E731
    files = []
    for item in md["npz"] if isinstance(md["npz"], list) else [md["npz"]]:
        item = resolve(item)
        files += sorted(item.glob("*.npz")) if item.is_dir() else [item]
    if not files:
        raise TrainConfigError(f"data.megadepth.npz: no scene-info .npz files in {md['npz']}")
    scenes = [MegaDepthDataset(resolve(md["root"]), f, md.get("min_overlap_score", 0.0),
                               img_resize=md.get("img_resize", 832), depth_pad=md.get("depth_pad", 2000),
                               symmetric=md.get("symmetric", False))
              for f in files]
    return torch.utils.data.ConcatDataset([s for s in scenes if len(s)])


@dataclass
class OptimConfig:
    lr: float = 4e-4
    weight_decay: float = 0.1
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    warmup_steps: int = 200
    warmup_ratio: float = 0.1
    total_steps: int = 20000
    min_lr_ratio: float = 0.05
    batch_size: int = 2
    accumulation: int = 2
    grad_clip: float = 0.0  # 0 = off (reference)


@dataclass
class TrainConfig:
    model: str = "vmatcher-t"
    model_overrides: dict[str, Any] = field(default_factory=dict)
    run_dir: str = "runs/train"
    seed: int = 66
    threads: int = 2
    precision: str = "auto"  # auto | bf16 | fp16 | fp32 (autocast dtype; auto: bf16 on a CPU with native bf16)
    channels_last: bool = True
    device: str = "cpu"
    convs_fp32: bool = False  # under bf16 autocast on CPU: convs in fp32 (for CPUs with a slow bf16 conv backward)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: dict[str, Any] = field(default_factory=dict)  # LossConfig fields
    # top-level modules kept fixed (no gradient, eval-mode batch norm), e.g. [backbone, vim_layers, norm_i, norm_f]
    # to fine-tune only fine_preprocess; empty trains everything (reference)
    freeze: list[str] = field(default_factory=list)
    checkpoint_minutes: float = 10.0
    val_every_steps: int = 250
    val_every_minutes: float = 0.0  # also validate when this much time passed (0 = off)
    log_every_steps: int = 10
    max_steps: int | None = None  # stop after this many optimizer steps in this process
    max_minutes: float | None = None  # stop after this many minutes in this process


def _build(cls, values: dict, where: str):
    known = {f.name: f for f in fields(cls)}
    types = typing.get_type_hints(cls)
    unknown = set(values) - set(known)
    if unknown:
        raise TrainConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; known: {', '.join(known)}")
    kwargs = {}
    for name, value in values.items():
        if name == "data":
            value = _build(DataConfig, value or {}, f"{where}.data")
        elif name == "optim":
            value = _build(OptimConfig, value or {}, f"{where}.optim")
            value.betas = tuple(value.betas)
        kwargs[name] = _coerce(value, types.get(name), f"{where}.{name}")
    return cls(**kwargs)


def _coerce(value: Any, kind: Any, where: str) -> Any:
    """Numbers that YAML leaves as strings (it reads ``1e-4`` without a dot as a string) -> the field's
    type; a value that is not a number there is an error naming the key."""
    if kind is float and isinstance(value, (str, int)) and not isinstance(value, bool):
        try:
            return float(value)
        except ValueError:
            raise TrainConfigError(f"{where}: expected a number, got {value!r}") from None
    if kind is int and isinstance(value, (str, float)) and not isinstance(value, bool):
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not number.is_integer():
            raise TrainConfigError(f"{where}: expected an integer, got {value!r}")
        return int(number)
    return value


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """Read a YAML training config; ``overrides`` are ``a.b=value`` strings (YAML-parsed values)."""
    import yaml

    values: dict = {}
    if path is not None:
        try:
            values = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as err:
            raise TrainConfigError(f"cannot read training config {path}: {err}") from None
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise TrainConfigError(f"override {item!r} must look like key=value")
        node = values
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(raw)
    cfg = _build(TrainConfig, values, str(path or "config"))
    return cfg


def lr_at(step: int, o: OptimConfig, optimizer_steps: int | None = None) -> float:
    """Cosine decay from ``lr`` (at ``warmup_steps``) to ``min_lr_ratio * lr`` (at ``total_steps``), times a
    linear warm-up from ``warmup_ratio`` to 1 over the optimizer's first ``warmup_steps`` steps.

    ``optimizer_steps`` is how many steps the optimizer state has taken (default ``step``: trained from
    scratch). A fresh AdamW moves every weight by about ``lr`` in its first steps whatever its gradient, so
    a run resumed from exported weights (no optimizer state) warms up again at its current point."""
    age = step if optimizer_steps is None else optimizer_steps
    warm = o.warmup_ratio + (1 - o.warmup_ratio) * age / max(1, o.warmup_steps) if age < o.warmup_steps else 1.0
    t = min(1.0, max(0, step - o.warmup_steps) / max(1, o.total_steps - o.warmup_steps))
    return warm * o.lr * (o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


def split_sources(cfg: DataConfig, base: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Load all sources and split them into (train, validation) by the ``holdout`` substrings."""
    items = []
    for s in cfg.sources:
        s = str(s)
        items.append(s if s.startswith("skimage:") or Path(s).is_absolute() else str((base / s).resolve()))
    sources = load_sources(items, cfg.max_side)
    sources = {k: v for k, v in sources.items() if not any(e in k for e in cfg.exclude)}
    val = {k: v for k, v in sources.items() if any(h in k for h in cfg.holdout)}
    train = {k: v for k, v in sources.items() if k not in val}
    return train, val


def _autocast(cfg: TrainConfig):
    device = cfg.device.split(":")[0]
    if cfg.precision == "fp32":
        return torch.autocast(device, enabled=False)
    dtype = torch.bfloat16 if cfg.precision == "bf16" else torch.float16
    return torch.autocast(device, dtype=dtype)


def _to_device(batch: dict, device: str) -> dict:
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


@torch.no_grad()
def validate(net: torch.nn.Module, dataset: HomographyDataset, cfg: TrainConfig, method: str = "poselib") -> dict[str, Any]:
    """Corner-error AUC@3/5/10 px of RANSAC homographies from the model's matches on fixed pairs."""
    modes = {m: m.training for m in net.modules()}  # restored one by one: frozen modules stay in eval mode
    net.eval()
    errors, n_matches, t0 = [], [], time.time()
    for i in range(len(dataset)):
        s = dataset[i]
        im0, im1 = s["image0"][None].to(cfg.device), s["image1"][None].to(cfg.device)
        with _autocast(cfg):
            out = net(im0, im1)
        k0, k1 = out["mkpts0_f"].float().cpu().numpy(), out["mkpts1_f"].float().cpu().numpy()
        H = estimate_homography(k0, k1, out["mconf"].float().cpu().numpy(), 3.0, 1024, method)
        errors.append(corner_error(H, s["H_0to1"].double().numpy(), tuple(im0.shape[-2:])))
        n_matches.append(len(k0))
    for m, training in modes.items():
        m.train(training)
    auc = pose_auc(errors, (3, 5, 10))
    return {"auc@3": auc[0], "auc@5": auc[1], "auc@10": auc[2], "median_corner_error": float(np.median(errors)),
            "mean_matches": float(np.mean(n_matches)), "pairs": len(errors), "seconds": time.time() - t0}


class Trainer:
    def __init__(self, cfg: TrainConfig, config_path: str | os.PathLike | None = None):
        try:
            cfg.precision = resolve_precision(cfg.precision, torch.device(cfg.device))
        except ValueError as e:
            raise TrainConfigError(f"precision: {e}") from None
        logger.info("training in %s on %s", cfg.precision, cfg.device)
        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        base = Path(config_path).resolve().parent.parent if config_path else Path.cwd()
        self.run_dir = Path(cfg.run_dir) if Path(cfg.run_dir).is_absolute() else (base / cfg.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        from ..model import VMatcher

        self.net = VMatcher(get_config(cfg.model, **cfg.model_overrides)).to(cfg.device).train()
        if cfg.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        if cfg.convs_fp32 and cfg.precision == "bf16":
            convs_in_fp32(self.net)
        self._freeze(cfg.freeze)
        o = cfg.optim
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=o.lr, betas=o.betas, eps=o.eps,
                                     weight_decay=o.weight_decay)
        self.loss_cfg = LossConfig(**cfg.loss)
        if cfg.data.kind not in DATA_KINDS:
            raise TrainConfigError(f"data.kind must be one of {', '.join(DATA_KINDS)}, not {cfg.data.kind!r}")
        if cfg.data.kind == "mixed" and not 0 < cfg.data.homography_fraction < 1:
            raise TrainConfigError("data.homography_fraction must be in (0, 1) for kind 'mixed', "
                                   f"not {cfg.data.homography_fraction}")
        train_src, val_src = split_sources(cfg.data, base) if cfg.data.sources else ({}, {})
        hcfg = HomographyConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.data.homography.items()})
        vcfg = copy.deepcopy(hcfg)
        for k, v in cfg.data.val_homography.items():
            setattr(vcfg, k, tuple(v) if isinstance(v, list) else v)
        # (dataset, share of batches) per source; a batch comes from one source (their keys differ)
        self.train_sets: list[tuple[torch.utils.data.Dataset, float]] = []
        if cfg.data.kind in ("megadepth", "mixed"):
            depth_share = 1.0 - cfg.data.homography_fraction if cfg.data.kind == "mixed" else 1.0
            self.train_sets.append((RandomPairs(megadepth_dataset(cfg.data.megadepth, base), cfg.data.epoch_length,
                                                cfg.seed, cfg.data.megadepth.get("max_angle", 0.0)), depth_share))
        if cfg.data.kind in ("homography", "mixed"):
            if not train_src:
                raise TrainConfigError(f"no training images in {cfg.data.sources} (after holdout {cfg.data.holdout})")
            share = cfg.data.homography_fraction if cfg.data.kind == "mixed" else 1.0
            self.train_sets.append((HomographyDataset(train_src, hcfg, length=cfg.data.epoch_length, seed=cfg.seed),
                                    share))
        self.val_set = (HomographyDataset(val_src, vcfg, length=cfg.data.val_pairs, seed=cfg.data.val_seed)
                        if val_src and cfg.data.val_pairs > 0 else None)
        (self.run_dir / "split.json").write_text(json.dumps(
            {"train": sorted(train_src), "val": sorted(val_src), "holdout_patterns": cfg.data.holdout,
             "exclude_patterns": cfg.data.exclude}, indent=1))
        self.step, self.samples, self.wall, self.best = 0, 0, 0.0, -1.0
        self.optimizer_steps = 0  # steps taken by this optimizer state (the warm-up follows it)
        self._stop = False

    def _freeze(self, names: list[str]) -> None:
        """Keep the named top-level modules fixed: no gradients (AdamW then skips them) and eval mode, so
        their batch norms use, and keep, the running statistics."""
        children = dict(self.net.named_children())
        unknown = [n for n in names if n not in children]
        if unknown:
            raise TrainConfigError(f"freeze: unknown module(s) {', '.join(map(str, unknown))}; "
                                   f"choose from {', '.join(children)}")
        for name in names:
            children[name].eval().requires_grad_(False)
        if names:
            trainable = sum(p.numel() for p in self.net.parameters() if p.requires_grad)
            logger.info("frozen: %s; %d trainable parameters", ", ".join(names), trainable)

    # -- checkpoints ---------------------------------------------------------------------------------
    def save(self, name: str = "last.ckpt", extra: dict | None = None) -> Path:
        state = {PREFIX + k: v.detach().cpu().contiguous() for k, v in self.net.state_dict().items()}
        ckpt = {"state_dict": state, "optimizer_states": [self.opt.state_dict()], "global_step": self.step,
                "vmatcher_hloc": {"config": json.loads(json.dumps(asdict(self.cfg), default=list)),
                                  "samples": self.samples, "wall_seconds": self.wall, "best": self.best,
                                  "optimizer_steps": self.optimizer_steps,
                                  "torch_rng": torch.get_rng_state(), **(extra or {})}}
        path = self.run_dir / name
        tmp = path.with_suffix(".tmp")
        torch.save(ckpt, tmp)
        os.replace(tmp, path)
        return path

    def resume(self, path: str | os.PathLike) -> None:
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
        except (OSError, RuntimeError) as err:
            raise VMatcherError(f"cannot read checkpoint {path}: {err}") from None
        state = {k[len(PREFIX):] if k.startswith(PREFIX) else k: v for k, v in ckpt["state_dict"].items()}
        self.net.load_state_dict(state, strict=True)
        # an exported weights file (``train export``) also resumes: weights + counters, fresh optimizer
        meta = ckpt.get("vmatcher_hloc") or {**ckpt.get("meta", {}),
                                             "wall_seconds": 3600 * float(ckpt.get("meta", {}).get("wall_hours") or 0)}
        self.step = int(ckpt.get("global_step", meta.get("global_step") or 0))
        self.optimizer_steps = 0  # a fresh optimizer warms up again (lr_at)
        if ckpt.get("optimizer_states"):
            self.opt.load_state_dict(ckpt["optimizer_states"][0])
            self.optimizer_steps = int(meta.get("optimizer_steps", self.step))
        self.samples, self.wall = int(meta.get("samples") or 0), float(meta.get("wall_seconds") or 0.0)
        self.best = float(meta.get("best", -1.0) if "best" in meta else -1.0)
        if "torch_rng" in meta:
            torch.set_rng_state(meta["torch_rng"])
        logger.info("resumed %s at step %d (%d samples, %.1f h)%s", path, self.step, self.samples, self.wall / 3600,
                    "" if self.optimizer_steps else f"; fresh optimizer: the lr warms up again over "
                    f"{self.cfg.optim.warmup_steps} steps")

    # -- loop ----------------------------------------------------------------------------------------
    def _next_batch(self) -> dict:
        """The next batch, all from one source: chosen by a draw seeded with the sample counter (resumable)."""
        shares = np.array([share for _, share in self.train_sets])
        pick = np.random.default_rng([self.cfg.seed, self.samples]).choice(len(shares), p=shares / shares.sum())
        dataset = self.train_sets[int(pick)][0]
        items = []
        for _ in range(self.cfg.optim.batch_size):
            dataset.set_epoch(self.samples // len(dataset))
            items.append(dataset[self.samples % len(dataset)])
            self.samples += 1
        return _to_device(default_collate(items), self.cfg.device)

    def _log_val(self, res: dict) -> None:
        res = {"step": self.step, "samples": self.samples, "wall_hours": self.wall / 3600, **res}
        with open(self.run_dir / "val_log.jsonl", "a") as f:
            f.write(json.dumps(res) + "\n")
        logger.info("val step %d: AUC@3/5/10 %.3f/%.3f/%.3f, median corner error %.2f px, %.0f matches",
                    self.step, res["auc@3"], res["auc@5"], res["auc@10"], res["median_corner_error"],
                    res["mean_matches"])
        score = res["auc@5"]
        if score > self.best:
            self.best = score
            self.save("best.ckpt", {"val": res})

    def run(self) -> None:
        cfg, o = self.cfg, self.cfg.optim
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: setattr(self, "_stop", True))
        csv_path = self.run_dir / "train_log.csv"
        columns = ["step", "samples", "wall_hours", "lr", "loss", "loss_c", "loss_f", "loss_l",
                   *(["loss_s"] if self.loss_cfg.subpixel_weight else []), "grad_norm", "num_gt", "num_pred",
                   "steps_per_s", "skipped"]
        new = not csv_path.exists() or csv_path.stat().st_size == 0
        if not new:  # a resumed run keeps the columns its log started with
            with open(csv_path, newline="") as f:
                columns = next(csv.reader(f))
        csv_file = open(csv_path, "a", newline="")
        writer = csv.DictWriter(csv_file, fieldnames=columns)
        if new:
            writer.writeheader()
        start, last_ckpt, last_val, last_log = time.time(), time.time(), time.time(), time.time()
        wall0, acc, n_acc, skipped, step0 = self.wall, {}, 0, 0, self.step
        from tqdm import tqdm

        bar = tqdm(total=o.total_steps, initial=self.step, mininterval=60, dynamic_ncols=False, ncols=100)
        while self.step < o.total_steps and not self._stop:
            lr = lr_at(self.step, o, self.optimizer_steps)
            for group in self.opt.param_groups:
                group["lr"] = lr
            self.opt.zero_grad(set_to_none=True)
            good = 0
            for _ in range(o.accumulation):
                batch = self._next_batch()
                with _autocast(cfg):
                    out, spv, fspv = training_forward(self.net, batch)
                    loss, scalars = total_loss(out, spv, fspv, self.loss_cfg, batch.get("mask0"), batch.get("mask1"))
                if not torch.isfinite(loss):
                    skipped += 1
                    continue
                (loss / o.accumulation).backward()
                good += 1
                scalars.update(num_gt=len(spv["spv_b_ids"]) / o.batch_size, num_pred=out["num_pred"] / o.batch_size)
                for k, v in scalars.items():
                    acc[k] = acc.get(k, 0.0) + v
                n_acc += 1
            if good == 0:
                continue
            params = [p for p in self.net.parameters() if p.grad is not None]
            gnorm = torch.nn.utils.clip_grad_norm_(params, o.grad_clip if o.grad_clip > 0 else float("inf"))
            if not torch.isfinite(gnorm):
                skipped += 1
                self.opt.zero_grad(set_to_none=True)
                continue
            self.opt.step()
            self.step += 1
            self.optimizer_steps += 1
            self.wall = wall0 + time.time() - start
            acc["grad_norm"] = acc.get("grad_norm", 0.0) + float(gnorm) * n_acc / max(1, good)
            bar.update(1)
            if self.step % cfg.log_every_steps == 0:
                now = time.time()
                row = {k: acc[k] / n_acc for k in acc}
                row.update(step=self.step, samples=self.samples, wall_hours=round(self.wall / 3600, 4), lr=lr,
                           steps_per_s=cfg.log_every_steps / (now - last_log), skipped=skipped)
                writer.writerow({k: (float(f"{v:.5g}") if isinstance(v, float) else v) for k, v in row.items()
                                 if k in columns})
                csv_file.flush()
                bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{lr:.1e}")
                acc, n_acc, last_log = {}, 0, now
            if time.time() - last_ckpt > cfg.checkpoint_minutes * 60:
                self.save()
                last_ckpt = time.time()
            due_steps = cfg.val_every_steps and self.step % cfg.val_every_steps == 0
            due_time = cfg.val_every_minutes and time.time() - last_val > cfg.val_every_minutes * 60
            if self.val_set is not None and (due_steps or due_time):
                self._log_val(validate(self.net, self.val_set, cfg))
                last_val = time.time()
            if cfg.max_steps is not None and self.step - step0 >= cfg.max_steps:
                break
            if cfg.max_minutes is not None and time.time() - start > cfg.max_minutes * 60:
                break
        bar.close()
        csv_file.close()
        self.wall = wall0 + time.time() - start
        self.save()
        logger.info("stopped at step %d; checkpoint %s", self.step, self.run_dir / "last.ckpt")

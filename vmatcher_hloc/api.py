"""Public API: ``load_model(...) -> Matcher`` and ``Matcher.match(image0, image1)``; the ``match-pair`` CLI."""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
import warnings
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import detect_variant, load_weights, read_checkpoint, read_state_dict
from .config import PRESETS, get_config
from .errors import CheckpointError
from .images import ImageLike, load_grayscale, prepare, to_original
from .model import VMatcher
from .model.fine import SUBPIXEL_MODES
from .precision import PRECISIONS, cpu_has_fast_bf16, resolve_precision  # noqa: F401 (public)
from .weights import resolve_weights

logger = logging.getLogger(__name__)

_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def channels_last_pays(device: torch.device, precision: str) -> torch.memory_format:
    """NHWC for the convs on the CPU (oneDNN's fast layout: bf16 and also ~10% for fp32) and for bf16."""
    fast = device.type == "cpu" or precision == "bf16"
    return torch.channels_last if fast else torch.contiguous_format


class Matcher:
    """A ready-to-use VMatcher: eval mode, BN fused, on its device, with its precision policy.

    ``net`` is the raw :class:`~vmatcher_hloc.model.VMatcher` module. Keypoints returned by :meth:`match`
    are in original-image pixels (hloc's convention, see :mod:`vmatcher_hloc.images`); image 0's keypoints
    lie on its pixel lattice, image 1's are refined to sub-pixel precision.
    """

    def __init__(self, net: VMatcher, device: torch.device, precision: str, name: str, weights: str):
        self.net, self.device, self.precision, self.name, self.weights = net, device, precision, name, weights

    def autocast(self):
        """The autocast context of this matcher's precision (softmax, norms and scan stay fp32 inside)."""
        if self.precision == "fp32":
            return nullcontext()
        return torch.autocast(self.device.type, dtype=_DTYPES[self.precision])

    def _memory_format(self) -> torch.memory_format:
        return channels_last_pays(self.device, self.precision)

    @torch.inference_mode()
    def forward(self, image0: torch.Tensor, image1: torch.Tensor, return_conf_matrix: bool = True) -> dict[str, Any]:
        """The raw reference outputs (spec §5.12) for (B, 1, H, W) tensors; ``return_conf_matrix=False``
        leaves out ``conf_matrix`` and never builds it (same matches, far less memory)."""
        fmt = self._memory_format()
        image0 = image0.to(self.device, torch.float32).contiguous(memory_format=fmt)
        image1 = image1.to(self.device, torch.float32).contiguous(memory_format=fmt)
        with self.autocast():
            return self.net(image0, image1, return_conf_matrix=return_conf_matrix)

    def match_tensors(self, image0: torch.Tensor, image1: torch.Tensor) -> dict[str, torch.Tensor]:
        """(1, 1, H, W) tensors in [0, 1] (H, W multiples of 8) -> keypoints in those tensors' pixels."""
        out = self.forward(image0, image1, return_conf_matrix=False)
        return {"keypoints0": out["mkpts0_f"].float(), "keypoints1": out["mkpts1_f"].float(),
                "scores": out["mconf"].float()}

    def match(self, image0: ImageLike, image1: ImageLike, resize_max: int | None = None,
              resize_force: bool = False) -> dict[str, Any]:
        """Match two images (paths or arrays: gray/RGB, uint8 or float in [0, 1], any size).

        ``resize_max``: long side at most this; with ``resize_force`` exactly this, enlarging too (hloc's
        names). Enlarging 2x costs ~4-6x the time and halves the error in original pixels (README, model card).

        Returns numpy ``keypoints0``, ``keypoints1`` (N, 2; x, y in original pixels), ``scores`` (N,)
        (probabilities, or logits in Opt mode), ``time`` (seconds of the network forward), ``sizes`` and
        ``processed_sizes`` ((w, h) of the originals and of what the network saw).
        """
        if resize_force and not resize_max:
            raise ValueError("resize_force (--resize-force) needs resize_max (--resize-max), the long side to resize to")
        prepared = [prepare(load_grayscale(img, name), resize_max, name=name, resize_force=resize_force)
                    for img, name in ((image0, _describe(image0, "image0")), (image1, _describe(image1, "image1")))]
        start = time.perf_counter()
        pred = self.match_tensors(prepared[0].tensor, prepared[1].tensor)
        elapsed = time.perf_counter() - start
        kpts = [to_original(pred[f"keypoints{i}"].cpu().numpy(), prepared[i].scale) for i in (0, 1)]
        return {"keypoints0": kpts[0], "keypoints1": kpts[1], "scores": pred["scores"].cpu().numpy(),
                "time": elapsed, "sizes": [p.original_size for p in prepared],
                "processed_sizes": [tuple(p.tensor.shape[:1:-1]) for p in prepared]}

    def __repr__(self) -> str:
        return (f"Matcher({self.name}, weights={self.weights}, device={self.device}, precision={self.precision}, "
                f"subpixel={self.net.config.fine.subpixel})")


def _describe(image: ImageLike, default: str) -> str:
    return str(image) if isinstance(image, (str, os.PathLike)) else default


RANDOM_INIT_WARNING = ("VMatcher {name} runs with RANDOM weights: matches are meaningless. "
                       "Use weights='official' (downloads the official checkpoint) or a checkpoint path; "
                       "`vmatcher-hloc weights list` shows what is available.")


def load_model(name: str = "vmatcher-t", weights: str | os.PathLike | None = None, device: str = "auto",
               precision: str = "auto", opt: bool = False, fuse: bool = True, **overrides: Any) -> Matcher:
    """Build a VMatcher preset and load its weights.

    ``weights``: None -> the weights shipped with the package for this model (random init with a loud
    warning when there are none), ``"official"`` -> the official checkpoint (cache, then download), or a
    checkpoint path (official Lightning format or a bare state_dict). ``opt`` selects Opt matching.
    ``overrides`` set config fields by name, e.g. ``thr=0.0, border_rm=0``. Weights written by this
    project's trainer record their sub-pixel refinement (``subpixel``), which applies unless overridden
    (``subpixel=None`` counts as not overridden).
    """
    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    path = resolve_weights(name, weights)
    checkpoint = read_checkpoint(path) if path is not None else None
    state = checkpoint.state if checkpoint is not None else None
    if state is not None and name not in PRESETS:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(PRESETS)}")
    if overrides.get("subpixel", "") is None:  # None: not chosen by the caller
        del overrides["subpixel"]
    if checkpoint is not None and "subpixel" not in overrides and checkpoint.meta.get("subpixel"):
        mode = checkpoint.meta["subpixel"]  # the refinement these weights were trained for
        if mode not in SUBPIXEL_MODES:
            raise CheckpointError(f"{path}: meta['subpixel'] is {mode!r}, not one of {', '.join(SUBPIXEL_MODES)}")
        overrides["subpixel"] = mode
    net = VMatcher(get_config(name, opt=opt, **overrides))
    if state is None:
        message = RANDOM_INIT_WARNING.format(name=name)
        warnings.warn(message, stacklevel=2)
        logger.warning(message)
        source = "random"
    else:
        load_weights(net, state, str(path))
        source = str(path)
    net.eval()
    if fuse:
        net.fuse()
    net.to(dev)
    net.to(memory_format=channels_last_pays(dev, prec))
    if dev.type == "cuda" and prec == "fp32":
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    return Matcher(net, dev, prec, name, source)


def load_model_from_checkpoint(path: str | os.PathLike, **kwargs: Any) -> Matcher:
    """Like :func:`load_model`, with the variant detected from the checkpoint's keys."""
    name = detect_variant(read_state_dict(path))
    return load_model(name, weights=path, **kwargs)


# ---------------------------------------------------------------------------------------------------
# CLI


def draw_matches(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                 correct: np.ndarray | None = None, max_lines: int = 2000) -> np.ndarray:
    """Side-by-side BGR picture; lines green where ``correct`` is True, red where False, else yellow."""
    import cv2

    def to_bgr(img: np.ndarray) -> np.ndarray:
        img = load_grayscale(img) if img.dtype != np.uint8 or img.ndim == 3 else img.astype(np.float32) / 255
        return cv2.cvtColor((img * 255).round().astype(np.uint8), cv2.COLOR_GRAY2BGR)

    a, b = to_bgr(image0), to_bgr(image1)
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[:a.shape[0], :a.shape[1]] = a
    canvas[:b.shape[0], a.shape[1]:] = b
    order = np.arange(len(kpts0))
    if len(order) > max_lines:
        order = np.random.default_rng(0).choice(len(order), max_lines, replace=False)
    for i in order:
        color = (0, 255, 255) if correct is None else ((0, 200, 0) if correct[i] else (0, 0, 255))
        p0 = tuple(int(round(v)) for v in kpts0[i])
        p1 = (int(round(kpts1[i][0])) + a.shape[1], int(round(kpts1[i][1])))
        cv2.line(canvas, p0, p1, color, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, color, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, color, -1, cv2.LINE_AA)
    return canvas


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default="vmatcher-t", choices=sorted(PRESETS))
    parser.add_argument("--weights", default=None, help="checkpoint path, 'official', or omitted for shipped")
    parser.add_argument("--opt", action="store_true", help="Opt matching (thresholded logits)")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    parser.add_argument("--subpixel", choices=SUBPIXEL_MODES,
                        help="sub-pixel refinement (default: the one the weights record, else reference)")
    parser.add_argument("--device", default="auto")


def add_resize_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--resize-max", type=int, default=None, help="resize so the long side is at most this")
    parser.add_argument("--resize-force", action="store_true",
                        help="resize the long side to exactly --resize-max, enlarging too (more precise, slower)")


def model_from_args(args: argparse.Namespace) -> Matcher:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the logger already reports random weights
        return load_model(args.model, args.weights, args.device, args.precision, args.opt,
                          subpixel=getattr(args, "subpixel", None))


def _cmd_match_pair(args: argparse.Namespace) -> int:
    import cv2

    matcher = model_from_args(args)
    images = [load_grayscale(p, str(p)) for p in (args.image0, args.image1)]
    matcher.match(images[0], images[1], args.resize_max, args.resize_force)  # warm-up (JIT kernels, allocator)
    result = matcher.match(images[0], images[1], args.resize_max, args.resize_force)
    print(f"{len(result['scores'])} matches in {result['time'] * 1000:.0f} ms "
          f"({matcher.name}, {matcher.precision}, {matcher.device}, weights: {matcher.weights})")
    if args.out:
        canvas = draw_matches((images[0] * 255).astype(np.uint8), (images[1] * 255).astype(np.uint8),
                              result["keypoints0"], result["keypoints1"])
        if not cv2.imwrite(str(args.out), canvas):
            raise ValueError(f"cannot write picture {args.out}")
        print(f"wrote {args.out}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "image0": str(args.image0), "image1": str(args.image1), "model": matcher.name,
            "weights": matcher.weights, "precision": matcher.precision, "time_s": result["time"],
            "keypoints0": result["keypoints0"].tolist(), "keypoints1": result["keypoints1"].tolist(),
            "scores": result["scores"].tolist()}))
        print(f"wrote {args.json}")
    return 0


def add_subcommands(subparsers: Any) -> None:
    p = subparsers.add_parser("match-pair", help="match two images, draw and/or export the matches")
    p.add_argument("image0", type=Path)
    p.add_argument("image1", type=Path)
    add_model_arguments(p)
    add_resize_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="match picture (PNG/JPG)")
    p.add_argument("--json", type=Path, default=None, help="write keypoints and scores as JSON")
    p.set_defaults(func=_cmd_match_pair)


__all__ = ["Matcher", "load_model", "load_model_from_checkpoint", "resolve_device", "resolve_precision",
           "CheckpointError"]

"""The Python API: ``load_model(...) -> Matcher`` and ``Matcher.match(image0, image1)``."""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections import OrderedDict
from contextlib import contextmanager, nullcontext
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from .checkpoint import detect_variant, load_weights, read_checkpoint
from .config import get_config
from .errors import CheckpointError
from .images import ImageLike, load_and_preprocess, to_original
from .model import VMatcher
from .model.fine import SUBPIXEL_MODES
from .precision import resolve_precision
from .registry import DEFAULT_VARIANT, DEFAULT_WEIGHTS, WEIGHT_SOURCES, get_model
from .rotation import (Angle, count_inliers, inside, is_quarter_turn, parse_rotations, rotate_image,
                       select_rotation, unrotate_keypoints)
from .weights import resolve_weights

logger = logging.getLogger(__name__)

_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def channels_last_pays(device: torch.device, precision: str) -> torch.memory_format:
    """NHWC for the convs on the CPU (oneDNN's fast layout) and for bf16."""
    fast = device.type == "cpu" or precision == "bf16"
    return torch.channels_last if fast else torch.contiguous_format


@contextmanager
def exact_fp32_matmuls(device: torch.device, precision: str) -> Iterator[None]:
    """On CUDA in fp32, turn TF32 off for the duration of the model's own calls (TF32 rounds the coarse
    similarities to 10 mantissa bits) and restore the caller's flags afterwards."""
    if device.type != "cuda" or precision != "fp32":
        yield
        return
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def confidence(mconf: torch.Tensor, opt: bool, thr: float) -> torch.Tensor:
    """The ``scores`` of every output, a confidence in [0, 1]: the dual-softmax probability in full mode;
    in Opt mode, where only logits exist, ``sigmoid(logit - thr)`` (0.5 at the coarse threshold)."""
    mconf = mconf.float()
    return torch.sigmoid(mconf - thr) if opt else mconf


class BackboneCache:
    """The backbone outputs of recently matched images, by image content (a BLAKE2 digest of the input
    tensor), least recently used first out, at most ``max_mb`` MB. The backbone sees one image, the rest of
    the network the pair: matching over many pairs meets each image in many of them (every image is in 9 of
    the 45 exhaustive pairs of 10 images). Outputs are the same bits as without the cache (the backbone runs
    each image alone, and batching two images does not change its results)."""

    def __init__(self, max_mb: float):
        self.max_bytes = int(max_mb * 2 ** 20)
        self.entries: OrderedDict[tuple, dict[str, torch.Tensor]] = OrderedDict()
        self.bytes = self.hits = self.misses = 0

    @staticmethod
    def _nbytes(feats: dict[str, torch.Tensor]) -> int:
        return sum(t.numel() * t.element_size() for t in feats.values())

    def features(self, backbone: torch.nn.Module, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """``backbone(image)`` for a (1, 1, H, W) CPU image, from the cache when this image was seen."""
        digest = hashlib.blake2b(image.contiguous().numpy().data, digest_size=16).digest()
        key = (tuple(image.shape), str(image.dtype), torch.is_autocast_enabled("cpu"), digest)
        if (feats := self.entries.get(key)) is not None:
            self.entries.move_to_end(key)
            self.hits += 1
            return feats
        self.misses += 1
        feats = backbone(image)
        size = self._nbytes(feats)
        if size <= self.max_bytes:
            self.entries[key] = feats
            self.bytes += size
            while self.bytes > self.max_bytes:
                self.bytes -= self._nbytes(self.entries.popitem(last=False)[1])
        return feats


class Matcher:
    """A ready-to-use VMatcher: eval mode, BN fused, on its device, with its precision policy.

    ``net`` is the raw :class:`~vmatcher_hloc.model.VMatcher` module. Keypoints returned by :meth:`match`
    are in original-image pixels (hloc's convention, see :mod:`vmatcher_hloc.images`); image 0's keypoints
    lie on its pixel lattice, image 1's are refined to sub-pixel precision. ``rotations``: the turns of image 1
    searched by :meth:`match_tensors` (:func:`~vmatcher_hloc.rotation.parse_rotations`; ``(0,)``: off).
    ``backbone_cache_mb`` > 0 keeps recent images' backbone outputs (:class:`BackboneCache`, CPU only).
    """

    def __init__(self, net: VMatcher, device: torch.device, precision: str, variant: str, weights: str,
                 rotations: Sequence[float] | None = None, backbone_cache_mb: float = 0):
        self.net, self.device, self.precision, self.variant, self.weights = net, device, precision, variant, weights
        self.rotations = parse_rotations(rotations)
        self.backbone_cache = BackboneCache(backbone_cache_mb) if backbone_cache_mb > 0 else None

    @property
    def opt(self) -> bool:
        return bool(self.net.config.coarse.skip_softmax)

    def autocast(self):
        """The autocast context of this matcher's precision (softmax, norms and scan stay fp32 inside)."""
        if self.precision == "fp32":
            return nullcontext()
        return torch.autocast(self.device.type, dtype=_DTYPES[self.precision])

    @torch.inference_mode()
    def forward(self, image0: torch.Tensor, image1: torch.Tensor, return_conf_matrix: bool = True) -> dict[str, Any]:
        """The raw reference outputs for (B, 1, H, W) tensors (``mconf``: probabilities, or logits in Opt
        mode); ``return_conf_matrix=False`` never builds ``conf_matrix`` (same matches, far less memory)."""
        fmt = channels_last_pays(self.device, self.precision)
        image0 = image0.to(self.device, torch.float32).contiguous(memory_format=fmt)
        image1 = image1.to(self.device, torch.float32).contiguous(memory_format=fmt)
        with exact_fp32_matmuls(self.device, self.precision), self.autocast():
            features = None
            if self.backbone_cache is not None and self.device.type == "cpu":
                features = tuple(self.backbone_cache.features(self.net.backbone, x) for x in (image0, image1))
            return self.net(image0, image1, return_conf_matrix=return_conf_matrix, features=features)

    def match_tensors(self, image0: torch.Tensor, image1: torch.Tensor) -> dict[str, Any]:
        """(1, 1, H, W) tensors in [0, 1] (H, W multiples of 8) -> ``keypoints0``, ``keypoints1`` in those
        tensors' pixels and ``scores`` in [0, 1] (:func:`confidence`); Opt mode adds the raw ``logits``.

        Every caller (:meth:`match`, hloc's dense pass) comes through here, so this is where the rotation
        search happens: with ``rotations`` on, image1 is matched turned by each angle (one forward each) and
        the turn with the most RANSAC inliers is kept (:mod:`vmatcher_hloc.rotation`). ``rotation`` (int) is
        the winning angle, counter-clockwise, by which image1 was turned (0 when off); keypoints1 are always
        in image1's own pixels.
        """
        turned = [self._match_turned(image0, image1, angle) for angle in self.rotations]
        best = 0 if len(turned) == 1 else select_rotation([count_inliers(p["keypoints0"], p["keypoints1"])
                                                           for p in turned])
        return {**turned[best], "rotation": self.rotations[best]}

    def _match_turned(self, image0: torch.Tensor, image1: torch.Tensor, angle: Angle) -> dict[str, torch.Tensor]:
        """One forward with image1 turned by ``angle``; its keypoints mapped back to the unturned image1 (a
        resampled turn's canvas is larger than image1: matches that map back outside it are dropped)."""
        out = self.forward(image0, rotate_image(image1, angle), return_conf_matrix=False)
        coarse = self.net.config.coarse
        size = tuple(image1.shape[-2:])
        pred = {"keypoints0": out["mkpts0_f"].float(),
                "keypoints1": unrotate_keypoints(out["mkpts1_f"].float(), angle, size),
                "scores": confidence(out["mconf"], self.opt, coarse.thr)}
        if self.opt:
            pred["logits"] = out["mconf"].float()
        if not is_quarter_turn(angle):
            keep = inside(pred["keypoints1"], size)
            pred = {k: v[keep] for k, v in pred.items()}
        return pred

    def match(self, image0: ImageLike, image1: ImageLike, resize_max: int | None = None,
              resize_force: bool = False) -> dict[str, Any]:
        """Match two images (paths or arrays: gray/RGB, uint8 or float in [0, 1], any size).

        ``resize_max``: long side at most this; with ``resize_force`` exactly this, enlarging too (hloc's
        names; enlarging 2x costs ~4-6x the time and roughly halves the error in original pixels).

        Returns numpy ``keypoints0``, ``keypoints1`` (N, 2; x, y in original pixels), ``scores`` (N,) in
        [0, 1], ``time`` (seconds of the network forwards, and of the inlier counts of a rotation search),
        ``sizes`` and ``processed_sizes`` ((w, h) of the originals and of what the network saw) and
        ``rotation``, the angle by which image1 was turned to match best (0 unless the model was loaded with
        ``rotations``).
        """
        if resize_force and not resize_max:
            raise ValueError("resize_force needs resize_max, the long side to resize to")
        prepared = [load_and_preprocess(image, resize_max, resize_force, name=_describe(image, f"image{i}"))
                    for i, image in enumerate((image0, image1))]
        start = time.perf_counter()
        pred = self.match_tensors(prepared[0].tensor[None], prepared[1].tensor[None])
        elapsed = time.perf_counter() - start
        result = {f"keypoints{i}": to_original(pred[f"keypoints{i}"].cpu(), p.scale).numpy()
                  for i, p in enumerate(prepared)}
        result.update({k: v.cpu().numpy() if isinstance(v, torch.Tensor) else v
                       for k, v in pred.items() if not k.startswith("keypoints")})
        result.update(time=elapsed, sizes=[p.original_size for p in prepared],
                      processed_sizes=[p.processed_size for p in prepared])
        return result

    def __repr__(self) -> str:
        search = f", rotations={list(self.rotations)}" if self.rotations != (0,) else ""
        return (f"Matcher(VMatcher-{self.variant}, weights={self.weights}, device={self.device}, "
                f"precision={self.precision}, opt={self.opt}, subpixel={self.net.config.fine.subpixel}{search})")


def _describe(image: ImageLike, default: str) -> str:
    return str(image) if isinstance(image, (str, os.PathLike)) else default


def load_model(variant: str | None = None, weights: str | os.PathLike = DEFAULT_WEIGHTS, device: str = "auto",
               precision: str = "auto", opt: bool = False, fuse: bool = True,
               rotations: Sequence[float] | None = None, backbone_cache_mb: float = 0, **overrides: Any) -> Matcher:
    """Build a VMatcher variant (``"B"``, ``"T"``, ``"B-Bi"``, ``"T-Bi"``) and load its weights.

    ``variant=None``: the variant of the checkpoint when ``weights`` is a path, else ``"B"`` (the paper's).

    ``weights``: ``"official"`` (default: the paper's checkpoint, downloaded once and cached),
    ``"shipped"`` (the file inside the package; works offline), a checkpoint path (official Lightning format
    or a bare state_dict), or ``"random"`` (random initialisation, for timing). ``opt`` selects Opt
    matching. ``rotations`` (e.g. ``[0, 90, 180, 270]``, exact quarter turns, or ``range(0, 360, 45)``;
    default off) turns on test-time rotation search: each pair costs one forward per angle, a resampled angle
    on a larger canvas (:meth:`Matcher.match_tensors`, :mod:`vmatcher_hloc.rotation`).
    ``backbone_cache_mb`` (default 0: off) keeps the backbone outputs of the most recent images up to that
    many MB (~90 MB per 1024x768 image), for matching many pairs that share images; results do not change.
    ``overrides`` set config fields by name, e.g. ``thr=0.0, border_rm=0``. Weights written by
    this project's trainer record their sub-pixel refinement (``subpixel``), which applies unless
    overridden (``subpixel=None`` counts as not overridden).
    """
    rotations = parse_rotations(rotations)  # a bad angle fails before any weights are read
    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    if variant is None and str(weights).lower() not in WEIGHT_SOURCES:
        path = resolve_weights(DEFAULT_VARIANT, weights)
        checkpoint = read_checkpoint(path)
        spec = get_model(detect_variant(checkpoint.state))
    else:
        spec = get_model(variant or DEFAULT_VARIANT)
        path = resolve_weights(spec.variant, weights)
        checkpoint = read_checkpoint(path) if path is not None else None
    if overrides.get("subpixel", "") is None:  # None: not chosen by the caller
        del overrides["subpixel"]
    if checkpoint is not None and "subpixel" not in overrides and checkpoint.meta.get("subpixel"):
        mode = checkpoint.meta["subpixel"]  # the refinement these weights were trained for
        if mode not in SUBPIXEL_MODES:
            raise CheckpointError(f"{path}: meta['subpixel'] is {mode!r}, not one of {', '.join(SUBPIXEL_MODES)}")
        overrides["subpixel"] = mode
    net = VMatcher(get_config(spec.variant, opt=opt, **overrides))
    if checkpoint is None:
        logger.warning("VMatcher-%s runs with random weights (weights='random'): matches are meaningless",
                       spec.variant)
        source = "random"
    else:
        load_weights(net, checkpoint.state, str(path))
        source = str(path)
    net.eval()
    if fuse:
        net.fuse()
    net.to(dev)
    net.to(memory_format=channels_last_pays(dev, prec))
    return Matcher(net, dev, prec, spec.variant, source, rotations, backbone_cache_mb)


def load_model_from_checkpoint(path: str | os.PathLike, **kwargs: Any) -> Matcher:
    """``load_model(weights=path)``: the variant detected from the checkpoint's keys."""
    return load_model(None, weights=path, **kwargs)


__all__ = ["Matcher", "load_model", "load_model_from_checkpoint", "resolve_device", "resolve_precision",
           "confidence", "CheckpointError"]

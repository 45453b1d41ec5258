"""The dense pass: hloc's image preprocessing (spec §5), the VMatcher model adapter (§9.3-9.4), matching to staging.

Preprocessing reproduces hloc's ``ImagePairDataset.preprocess``: cv2 ``INTER_AREA`` to ``resize_max`` (long side,
Python ``round``), then both sides floored to multiples of ``dfactor`` with torchvision's tensor resize, i.e.
``interpolate(mode="bilinear", align_corners=False, antialias=True)`` (torchvision is not a dependency).
Keypoints map back with hloc's ``(k + 0.5) * s - 0.5``.
"""

from __future__ import annotations

import importlib
import logging
import warnings
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Dict, Iterable, List, Optional, Tuple

import cv2
import numpy as np
import torch

from ..errors import ImageError
from ..images import read_image
from .h5io import Staging, names_to_pair

logger = logging.getLogger(__name__)

DEFAULT_PREPROCESSING = {"grayscale": True, "resize_max": 1024, "dfactor": 8, "cache_images": False}


# ---------------------------------------------------------------------------------------------------------------
# preprocessing

def resize_tensor(image: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    """torchvision ``functional.resize(tensor, size=[h, w])`` (bilinear, antialias): no-op if unchanged."""
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    return torch.nn.functional.interpolate(image[None], size=list(size), mode="bilinear", align_corners=False,
                                           antialias=True)[0]


def preprocess(image: np.ndarray, conf: SimpleNamespace) -> Tuple[torch.Tensor, np.ndarray]:
    """hloc ``ImagePairDataset.preprocess``: uint8 image -> ((C, H', W') float32 in [0, 1], scale (2,) float64)."""
    image = image.astype(np.float32, copy=False)
    size = image.shape[:2][::-1]
    if conf.resize_max:
        scale = conf.resize_max / max(size)
        if scale < 1.0:
            size_new = tuple(int(round(x * scale)) for x in size)
            image = cv2.resize(image, size_new, interpolation=cv2.INTER_AREA)
    if conf.grayscale:
        assert image.ndim == 2, image.shape
        image = image[None]
    else:
        image = image.transpose((2, 0, 1))
    tensor = torch.from_numpy(image / 255.0).float()
    size_new = tuple(int(x // conf.dfactor * conf.dfactor) for x in tensor.shape[-2:])
    if min(size_new) < 8:
        raise ImageError(f"image too small: {size[0]}x{size[1]} px gives {size_new[1]}x{size_new[0]} after "
                         f"resizing (dfactor {conf.dfactor})")
    tensor = resize_tensor(tensor, size_new)
    scale = np.array(size) / np.array(size_new)[::-1]
    return tensor, scale


def scale_keypoints(kpts: torch.Tensor, scale: np.ndarray) -> torch.Tensor:
    """Processed -> original pixels, ``(k + 0.5) * s - 0.5`` with hloc's exact float32 operations."""
    kpts = kpts + 0.5
    if np.any(scale != 1.0):
        kpts = kpts * kpts.new_tensor(scale)
    return kpts - 0.5


class ImageLoader:
    """Reads and preprocesses images, with a small cache (pairs share images) and a prefetch thread."""

    def __init__(self, image_dir: Path, conf: dict, cache_size: int = 32):
        self.image_dir = Path(image_dir)
        self.conf = SimpleNamespace(**{**DEFAULT_PREPROCESSING, **conf})
        self.cache: OrderedDict[str, tuple] = OrderedDict()
        self.cache_size = cache_size if not self.conf.cache_images else 10**9

    def load(self, name: str) -> Tuple[torch.Tensor, np.ndarray]:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        path = self.image_dir / name
        try:
            image = read_image(path, self.conf.grayscale)
        except ImageError as err:
            raise ImageError(f"image {name!r}: {err}") from None
        try:
            item = preprocess(image, self.conf)
        except ImageError as err:
            raise ImageError(f"image {name!r}: {err}") from None
        self.cache[name] = item
        if len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return item

    def iterate(self, pairs: List[Tuple[str, str]]) -> Iterable[tuple]:
        """``(image0, image1, scale0, scale1, name0, name1)`` per pair, the next pair read in a worker thread."""
        def get(pair):
            return (*self.load(pair[0]), *self.load(pair[1]))

        if not pairs:
            return
        with ThreadPoolExecutor(1) as pool:
            future = pool.submit(get, pairs[0])
            for i, pair in enumerate(pairs):
                im0, s0, im1, s1 = future.result()
                if i + 1 < len(pairs):
                    future = pool.submit(get, pairs[i + 1])
                yield im0, im1, s0, s1, pair[0], pair[1]


# ---------------------------------------------------------------------------------------------------------------
# models

VARIANTS = {"b": "vmatcher-b", "t": "vmatcher-t", "vmatcher-b": "vmatcher-b", "vmatcher-t": "vmatcher-t",
            "b-bi": "vmatcher-b-bi", "t-bi": "vmatcher-t-bi", "vmatcher-b-bi": "vmatcher-b-bi",
            "vmatcher-t-bi": "vmatcher-t-bi"}

DEFAULT_MODEL_CONF = {"name": "vmatcher", "weights": "B", "checkpoint": None, "opt": False,
                      "match_threshold": None, "max_num_matches": None, "border_rm": None,
                      "subpixel": None,  # None: what the weights record, else "reference" / "softargmax"
                      "precision": "fp32", "device": "auto"}


def resolve_model(conf: Dict[str, Any]) -> Tuple[str, Optional[str]]:
    """``(model name, weights)`` for :func:`vmatcher_hloc.api.load_model` from a dense conf's ``model`` dict.

    ``weights`` "B"/"T" (or "vmatcher-b", ...) picks the variant, whose file is ``checkpoint`` (None: shipped default,
    random with a warning until trained weights ship; "official": the official download; else a path).
    Any other ``weights`` value is itself the file ("official" or a path) for the variant ``variant`` (default B).
    """
    weights = conf.get("weights", "B")
    key = str(weights).lower() if weights is not None else None
    if key in VARIANTS:
        return VARIANTS[key], conf.get("checkpoint")
    variant = VARIANTS.get(str(conf.get("variant", "B")).lower())
    if variant is None:
        raise ValueError(f"unknown VMatcher variant {conf.get('variant')!r}; choose one of B, T, B-Bi, T-Bi")
    return variant, (None if weights is None else str(weights))


class VMatcherDense(torch.nn.Module):
    """hloc's dense-matcher contract (spec §9.3/9.4): ``{"image0", "image1"}`` -> keypoints0 (refined), keypoints1,
    scores.

    VMatcher refines its image1 and keeps its image0 on the pixel lattice (half-integer coordinates), so the network
    is called with hloc's images swapped and the outputs swapped back, exactly like hloc's LoFTR wrapper.
    Outputs are unbatched float32 tensors in the pixels of the given tensors.
    """

    def __init__(self, conf: Dict[str, Any]):
        super().__init__()
        from ..api import load_model

        self.conf = {**DEFAULT_MODEL_CONF, **conf}
        name, weights = resolve_model(self.conf)
        overrides = {}
        if self.conf.get("match_threshold") is not None:
            overrides["thr"] = float(self.conf["match_threshold"])
        if self.conf.get("border_rm") is not None:
            overrides["border_rm"] = int(self.conf["border_rm"])
        self.matcher = load_model(name, weights, device=self.conf.get("device") or "auto",
                                  precision=self.conf.get("precision") or "fp32",
                                  opt=bool(self.conf.get("opt")), subpixel=self.conf.get("subpixel"), **overrides)
        self.net = self.matcher.net  # registered so that .to(device) / .eval() reach the network

    @staticmethod
    def _gray(image: torch.Tensor) -> torch.Tensor:
        if image.shape[1] == 3:  # colour preprocessing: VMatcher is a grayscale model
            weights = image.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
            image = (image * weights).sum(1, keepdim=True)
        return image

    @torch.no_grad()
    def forward(self, data: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        self.matcher.device = next(self.net.parameters()).device  # follows .to() on an enclosing hloc model
        image0, image1 = self._gray(data["image0"]), self._gray(data["image1"])
        pred = self.matcher.match_tensors(image1, image0)  # VMatcher image0 = hloc image1 (grid side)
        kpts0, kpts1, scores = pred["keypoints1"], pred["keypoints0"], pred["scores"]
        top_k = self.conf.get("max_num_matches")
        if top_k is not None and len(scores) > top_k:
            keep = torch.argsort(scores, descending=True)[:top_k]
            kpts0, kpts1, scores = kpts0[keep], kpts1[keep], scores[keep]
        return {"keypoints0": kpts0.float().reshape(-1, 2), "keypoints1": kpts1.float().reshape(-1, 2),
                "scores": scores.float().reshape(-1)}


#: extra dense matchers by name (tests register fakes); "pkg.module:attr" names are imported
MATCHERS: Dict[str, Callable[[dict], Callable]] = {"vmatcher": VMatcherDense}


def register_matcher(name: str, factory: Callable[[dict], Callable]) -> None:
    """Make ``conf["model"]["name"] == name`` build ``factory(model_conf)`` (a callable ``data -> pred``)."""
    MATCHERS[name] = factory


def build_model(model_conf: Dict[str, Any], device: torch.device):
    name = model_conf["name"]
    if name in MATCHERS:
        factory = MATCHERS[name]
    elif ":" in name:
        module, attr = name.split(":", 1)
        factory = getattr(importlib.import_module(module), attr)
    else:
        raise ValueError(f"unknown dense matcher {name!r}; known: {', '.join(MATCHERS)} (or 'module:attr')")
    model = factory(model_conf)
    if isinstance(model, torch.nn.Module):
        model = model.eval().to(device)
    return model


def resolve_dense_device(model_conf: Dict[str, Any]) -> torch.device:
    device = model_conf.get("device") or "auto"
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


# ---------------------------------------------------------------------------------------------------------------
# the dense pass

def valid_matches(kpts0: np.ndarray, kpts1: np.ndarray, scores: np.ndarray, pair: str):
    """Drop raw matches with non-finite values (they would break KD-trees and cell keys), with a warning."""
    ok = np.isfinite(kpts0).all(1) & np.isfinite(kpts1).all(1) & np.isfinite(scores)
    if not ok.all():
        logger.warning("Pair %s: dropped %d non-finite matches.", pair, int((~ok).sum()))
        kpts0, kpts1, scores = kpts0[ok], kpts1[ok], scores[ok]
    return kpts0, kpts1, scores


@torch.no_grad()
def run_dense(conf: dict, pairs: List[Tuple[str, str]], image_dir: Path, staging: Staging,
              existing_refs: Iterable[str] = (), progress: bool = True) -> Dict[str, int]:
    """Match ``pairs`` (hloc's ``match_dense``, spec §6) into ``staging``; returns ``{pair key: #matches}``.

    A pair whose first image already has fixed keypoints is run flipped, so the refined side is always the image
    whose keypoints get quantized.
    """
    from tqdm import tqdm

    existing_refs = set(existing_refs)
    counts: Dict[str, int] = {}
    if not pairs:
        return counts
    device = resolve_dense_device(conf["model"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random-weights warning is also logged
        model = build_model(conf["model"], device)
    loader = ImageLoader(image_dir, conf.get("preprocessing", {}))
    logger.info("Performing dense matching...")
    for image0, image1, scale0, scale1, name0, name1 in tqdm(loader.iterate(pairs), total=len(pairs),
                                                             smoothing=0.1, disable=not progress,
                                                             desc="dense matching"):
        image0, image1 = image0[None].to(device), image1[None].to(device)
        flipped = name0 in existing_refs
        if flipped:
            pred = model({"image0": image1, "image1": image0})
            pred = {**pred, "keypoints0": pred["keypoints1"], "keypoints1": pred["keypoints0"]}
        else:
            pred = model({"image0": image0, "image1": image1})
        kpts0 = scale_keypoints(pred["keypoints0"].reshape(-1, 2), scale0).cpu().numpy()
        kpts1 = scale_keypoints(pred["keypoints1"].reshape(-1, 2), scale1).cpu().numpy()
        scores = pred["scores"].reshape(-1).cpu().numpy()
        key = names_to_pair(name0, name1)
        kpts0, kpts1, scores = valid_matches(kpts0, kpts1, scores, key)
        staging.add(key, kpts0, kpts1, scores, flipped)
        counts[key] = len(scores)
    staging.flush()
    del model
    return counts

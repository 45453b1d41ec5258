"""The dense pass: images through :mod:`vmatcher_hloc.images`, the VMatcher model adapter, matching to staging.

Preprocessing is hloc's (see :mod:`vmatcher_hloc.images`); keypoints map back with hloc's ``(k + 0.5) * s - 0.5``.
"""

from __future__ import annotations

import importlib
import logging
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch

from ..errors import ImageError
from ..h5io import Staging, names_to_pair
from ..images import load_and_preprocess, to_original
from .confs import DEFAULT_MODEL_CONF

logger = logging.getLogger(__name__)

DEFAULT_PREPROCESSING = {"grayscale": True, "resize_max": 1024, "dfactor": 8, "cache_images": False}


class ImageLoader:
    """Reads and preprocesses images, with a small cache (pairs share images) and a prefetch thread."""

    def __init__(self, image_dir: Path, conf: dict, cache_size: int = 32):
        self.image_dir = Path(image_dir)
        self.conf = {**DEFAULT_PREPROCESSING, **conf}
        if not self.conf["grayscale"]:
            raise ValueError("preprocessing.grayscale must be True: VMatcher matches grayscale images")
        self.cache: OrderedDict[str, tuple] = OrderedDict()
        self.cache_size = cache_size if not self.conf["cache_images"] else 10**9

    def load(self, name: str) -> tuple[torch.Tensor, np.ndarray]:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        try:
            prepared = load_and_preprocess(self.image_dir / name, self.conf["resize_max"],
                                           self.conf.get("resize_force", False), self.conf["dfactor"])
        except ImageError as err:
            raise ImageError(f"image {name!r}: {err}") from None
        item = (prepared.tensor, prepared.scale)
        self.cache[name] = item
        if len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return item

    def iterate(self, pairs: list[tuple[str, str]]) -> Iterable[tuple]:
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

class VMatcherDense(torch.nn.Module):
    """hloc's dense-matcher contract: ``{"image0", "image1"}`` -> keypoints0 (refined), keypoints1, scores in [0, 1].

    VMatcher refines its image1 and keeps its image0 on the pixel lattice (half-integer coordinates), so the network
    is called with hloc's images swapped and the outputs swapped back, exactly like hloc's LoFTR wrapper.
    Outputs are unbatched float32 tensors in the pixels of the given tensors.
    """

    def __init__(self, conf: dict[str, Any]):
        super().__init__()
        from ..api import load_model

        self.conf = {**DEFAULT_MODEL_CONF, **conf}
        unknown = sorted(set(self.conf) - set(DEFAULT_MODEL_CONF))
        if unknown:
            raise ValueError(f"unknown keys in the VMatcher model conf: {unknown}; known: "
                             f"{', '.join(DEFAULT_MODEL_CONF)}")
        overrides = {}
        if self.conf.get("match_threshold") is not None:
            overrides["thr"] = float(self.conf["match_threshold"])
        if self.conf.get("border_rm") is not None:
            overrides["border_rm"] = int(self.conf["border_rm"])
        self.matcher = load_model(self.conf["variant"], self.conf["weights"], device=self.conf["device"] or "auto",
                                  precision=self.conf["precision"] or "auto",
                                  opt=bool(self.conf.get("opt")), subpixel=self.conf.get("subpixel"), **overrides)
        self.net = self.matcher.net  # registered so that .to(device) / .eval() reach the network

    @staticmethod
    def _gray(image: torch.Tensor) -> torch.Tensor:
        if image.shape[1] == 3:  # colour preprocessing: VMatcher is a grayscale model
            weights = image.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
            image = (image * weights).sum(1, keepdim=True)
        return image

    @torch.no_grad()
    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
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
MATCHERS: dict[str, Callable[[dict], Callable]] = {"vmatcher": VMatcherDense}


def register_matcher(name: str, factory: Callable[[dict], Callable]) -> None:
    """Make ``conf["model"]["name"] == name`` build ``factory(model_conf)`` (a callable ``data -> pred``)."""
    MATCHERS[name] = factory


def build_model(model_conf: dict[str, Any], device: torch.device) -> Callable:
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


def resolve_dense_device(model_conf: dict[str, Any]) -> torch.device:
    device = model_conf.get("device") or "auto"
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


# ---------------------------------------------------------------------------------------------------------------
# the dense pass

def valid_matches(kpts0: np.ndarray, kpts1: np.ndarray, scores: np.ndarray,
                  pair: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop raw matches with non-finite values (they would break KD-trees and cell keys), with a warning."""
    ok = np.isfinite(kpts0).all(1) & np.isfinite(kpts1).all(1) & np.isfinite(scores)
    if not ok.all():
        logger.warning("Pair %s: dropped %d non-finite matches.", pair, int((~ok).sum()))
        kpts0, kpts1, scores = kpts0[ok], kpts1[ok], scores[ok]
    return kpts0, kpts1, scores


@torch.no_grad()
def run_dense(conf: dict, pairs: list[tuple[str, str]], image_dir: Path, staging: Staging,
              existing_refs: Iterable[str] = (), progress: bool = True) -> dict[str, int]:
    """Match ``pairs`` (hloc's ``match_dense``) into ``staging``; returns ``{pair key: #matches}``.

    A pair whose first image already has fixed keypoints is run flipped, so the refined side is always the image
    whose keypoints get quantized.
    """
    from tqdm import tqdm

    existing_refs = set(existing_refs)
    counts: dict[str, int] = {}
    if not pairs:
        return counts
    device = resolve_dense_device(conf["model"])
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
        kpts0 = to_original(pred["keypoints0"].reshape(-1, 2).cpu(), scale0).numpy()
        kpts1 = to_original(pred["keypoints1"].reshape(-1, 2).cpu(), scale1).numpy()
        scores = pred["scores"].reshape(-1).cpu().numpy()
        key = names_to_pair(name0, name1)
        kpts0, kpts1, scores = valid_matches(kpts0, kpts1, scores, key)
        staging.add(key, kpts0, kpts1, scores, flipped)
        counts[key] = len(scores)
    staging.flush()
    del model
    return counts

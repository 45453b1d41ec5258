"""The dense pass: images through :mod:`vmatcher_hloc.images`, the VMatcher model adapter, matching to staging.

Preprocessing is hloc's (see :mod:`vmatcher_hloc.images`); keypoints map back with hloc's ``(k + 0.5) * s - 0.5``.
"""

from __future__ import annotations

import importlib
import logging
from collections import OrderedDict
from dataclasses import dataclass
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import torch

from ..errors import ImageError
from ..h5io import Staging, names_to_pair
from ..images import decode_image, load_and_preprocess, preprocess, to_original
from .confs import DEFAULT_MODEL_CONF

logger = logging.getLogger(__name__)

DEFAULT_PREPROCESSING = {"grayscale": True, "resize_max": 1024, "dfactor": 8, "cache_images": False}


class ImageLoader:
    """Reads and preprocesses images, with a small cache (pairs share images) and a prefetch thread.

    ``blobs`` (name -> file bytes, e.g. sent to a remote worker) are decoded instead of reading ``image_dir``;
    pixels and error messages are the same either way.
    """

    def __init__(self, image_dir: Path, conf: dict, cache_size: int = 32):
        self.image_dir = Path(image_dir)
        self.conf = {**DEFAULT_PREPROCESSING, **conf}
        if not self.conf["grayscale"]:
            raise ValueError("preprocessing.grayscale must be True: VMatcher matches grayscale images")
        self.cache: OrderedDict[str, tuple] = OrderedDict()
        self.cache_size = cache_size if not self.conf["cache_images"] else 10**9
        self.blobs: dict[str, bytes] = {}

    def load(self, name: str) -> tuple[torch.Tensor, np.ndarray]:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        resize = (self.conf["resize_max"], self.conf.get("resize_force", False), self.conf["dfactor"])
        try:
            if name in self.blobs:
                label = str(self.image_dir / name)
                prepared = preprocess(decode_image(self.blobs[name], label).astype(np.float32), *resize, label)
            else:
                prepared = load_and_preprocess(self.image_dir / name, *resize)
        except ImageError as err:
            raise ImageError(f"image {name!r}: {err}") from None
        item = (prepared.tensor, prepared.scale)
        self.cache[name] = item
        if len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return item

    def iterate(self, pairs: list[tuple[str, str]]) -> Iterable[tuple]:
        """``(image0, image1, scale0, scale1, name0, name1)`` per pair, the next pair read in a worker thread.

        A pair whose images cannot be read raises :class:`ImageError` naming the pair, after the pairs before it.
        """
        def get(pair):
            try:
                return (*self.load(pair[0]), *self.load(pair[1]))
            except ImageError as err:
                raise ImageError(f"pair {pair[0]!r} {pair[1]!r}: {err}") from None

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
    Outputs are unbatched float32 tensors in the pixels of the given tensors, and ``rotation``: the angle by which
    hloc's image1 matched best turned (``model.rotations``, the rotation search of
    :meth:`~vmatcher_hloc.api.Matcher.match_tensors`; 0 when off).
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
                                  opt=bool(self.conf.get("opt")), subpixel=self.conf.get("subpixel"),
                                  rotations=self.conf.get("rotations"),
                                  backbone_cache_mb=self.conf.get("backbone_cache_mb") or 0, **overrides)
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
        # VMatcher turned hloc's image0 by r to match hloc's image1: the same as turning image1 by -r
        return {"keypoints0": kpts0.float().reshape(-1, 2), "keypoints1": kpts1.float().reshape(-1, 2),
                "scores": scores.float().reshape(-1), "rotation": -pred.get("rotation", 0) % 360}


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


@dataclass
class PairResult:
    """Raw dense matches of one pair in original-image pixels, ready to be staged."""

    pair: tuple[str, str]
    key: str
    kpts0: np.ndarray
    kpts1: np.ndarray
    scores: np.ndarray
    flipped: bool
    turned: bool


class DenseMatcher:
    """One loaded model and an image loader: pairs -> :class:`PairResult` (the local pass and every worker)."""

    def __init__(self, conf: dict, image_dir: Path):
        self.device = resolve_dense_device(conf["model"])
        self.model = build_model(conf["model"], self.device)
        self.loader = ImageLoader(image_dir, conf.get("preprocessing", {}))

    @torch.no_grad()
    def match(self, pairs: list[tuple[str, str]], flipped: list[bool]) -> Iterator[PairResult]:
        """Match ``pairs`` in order; ``flipped[i]`` runs pair i with its images swapped (see :func:`run_dense`)."""
        model, device = self.model, self.device
        for i, (image0, image1, scale0, scale1, name0, name1) in enumerate(self.loader.iterate(pairs)):
            image0, image1 = image0[None].to(device), image1[None].to(device)
            if flipped[i]:
                pred = model({"image0": image1, "image1": image0})
                pred = {**pred, "keypoints0": pred["keypoints1"], "keypoints1": pred["keypoints0"]}
            else:
                pred = model({"image0": image0, "image1": image1})
            kpts0 = to_original(pred["keypoints0"].reshape(-1, 2).cpu(), scale0).numpy()
            kpts1 = to_original(pred["keypoints1"].reshape(-1, 2).cpu(), scale1).numpy()
            scores = pred["scores"].reshape(-1).cpu().numpy()
            key = names_to_pair(name0, name1)
            kpts0, kpts1, scores = valid_matches(kpts0, kpts1, scores, key)
            turned = bool(pred.get("rotation"))  # nonzero whichever way round the pair ran
            yield PairResult((name0, name1), key, kpts0, kpts1, scores, bool(flipped[i]), turned)


def stage_result(staging: Staging, result: PairResult) -> None:
    """Put one pair's raw matches into ``staging`` (the only place the dense pass writes)."""
    staging.add(result.key, result.kpts0, result.kpts1, result.scores, result.flipped)


def log_rotations(turned: int, total: int) -> None:
    """One line on the rotation search when it turned any pair."""
    if turned:
        logger.info("Rotation search: %d of %d pairs matched best with one image turned.", turned, total)


@torch.no_grad()
def run_dense(conf: dict, pairs: list[tuple[str, str]], image_dir: Path, staging: Staging,
              existing_refs: Iterable[str] = (), progress: bool = True) -> dict[str, int]:
    """Match ``pairs`` (hloc's ``match_dense``) into ``staging``; returns ``{pair key: #matches}``.

    A pair whose first image already has fixed keypoints is run flipped, so the refined side is always the image
    whose keypoints get quantized. Pairs matched before an error are staged.
    """
    from tqdm import tqdm

    existing_refs = set(existing_refs)
    counts: dict[str, int] = {}
    if not pairs:
        return counts
    matcher = DenseMatcher(conf, image_dir)
    turned = 0
    logger.info("Performing dense matching...")
    try:
        results = matcher.match(pairs, [name0 in existing_refs for name0, _ in pairs])
        for result in tqdm(results, total=len(pairs), smoothing=0.1, disable=not progress, desc="dense matching"):
            stage_result(staging, result)
            counts[result.key] = len(result.scores)
            turned += result.turned
    finally:
        staging.flush()
    log_rotations(turned, len(pairs))
    del matcher
    return counts

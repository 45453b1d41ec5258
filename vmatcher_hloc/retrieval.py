"""Built-in global descriptors for image retrieval, from VMatcher's own features (no extra weights).

``vmatcher-hloc map --pairs retrieval:K`` needs one global descriptor per image. An hloc descriptor file
(NetVLAD, MegaLoc, ... : HDF5, ``/<image name>/global_descriptor`` (D,) float) is the better choice when one
exists; without one, :func:`compute_global_descriptors` writes a file in the same layout from the network's
1/8 features, and :func:`pairs_from_global` turns either kind of file into symmetric top-K pairs.

Pooling (``DEFAULT_POOLING`` = ``"backbone-mean"``): the VGG backbone's 1/8 feature map (256 channels,
post-ReLU), each location L2-normalised, averaged over the image, L2-normalised. Chosen by measurement
(``tools/retrieval_recall.py``, shipped T weights, CPU, resize_max 512, GT overlap = >= 30 SIFT matches
surviving a RANSAC fundamental-matrix check). Recall@K of the GT pairs by the symmetric top-K pairs:

=====================  ========  ========  ==============  ==============  =====================
pooling                5 scenes  5 scenes  mixed (93 img)  mixed (93 img)  cost per image (2 CPU
                       @K=5      @K=10     @K=5            @K=10           threads, 512 px)
=====================  ========  ========  ==============  ==============  =====================
random descriptors     0.64      0.86      0.11            0.21            -
backbone-mean (chosen) 0.79      0.96      0.67            0.87            0.4 s (backbone only)
backbone-gem (p=3)     0.77      0.95      0.63            0.84            0.4 s
backbone-mean-pow      0.79      0.96      0.67            0.87            0.4 s
stack-mean             0.76      0.95      0.61            0.83            2.3 s (image paired
                                                                           with itself)
stack-gem              0.72      0.93      0.53            0.77            2.3 s
VLAD-lite (k=16)       0.79      0.96      0.68            0.87            0.4 s + k-means on the
                                                                           collection (tool only)
=====================  ========  ========  ==============  ==============  =====================

"5 scenes" pools the GT pairs of the per-scene runs (sacre_coeur 10, sceaux_castle 11, phototourism 13,
hololens office 32, 7-Scenes kitchen 27 images); "mixed" retrieves among all 93 images at once. The features
after the Mamba/attention stack are no better and cost ~6x more: the stack is run on the image paired with
itself (its ``cross`` layers need a second image), i.e. twice. Power normalisation and VLAD-lite (whose
vocabulary must be fitted on the collection) add nothing measurable, so the shipped pooling is the simplest.

File: float32, L2-normalised, written as hloc does; resumable (names already in the file are skipped unless
``overwrite``); the file records the settings (``vmatcher_retrieval`` attribute) so a resumed run never mixes
descriptors of another pooling, model or resolution. Progress is saved atomically every few images (a copy of
the file is appended to and renamed over it), so an interrupted run keeps what it had finished.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import h5py
import numpy as np
import torch

from .errors import ImageError, VMatcherError
from .h5io import _fsync_dir, check_name, fsync_file, names_with_dataset, start_copy
from .images import load_and_preprocess
from .pairs import _retrieve, _select, write_pairs

logger = logging.getLogger(__name__)

Pair = Tuple[str, str]

DATASET = "global_descriptor"
FINGERPRINT_ATTR = "vmatcher_retrieval"
#: ``<stage>-<pool>``: stage ``backbone`` (VGG 1/8 features) or ``stack`` (coarse features after the
#: Mamba/attention stack, image paired with itself); pool ``mean`` (of L2-normalised local features),
#: ``gem`` (generalised mean, p=3), ``mean-pow`` (``mean`` then signed square root) or ``mac`` (max).
STAGES = ("backbone", "stack")
POOLS = ("mean", "gem", "mean-pow", "mac")
DEFAULT_POOLING = "backbone-mean"
GEM_P = 3.0


class RetrievalError(VMatcherError):
    """A global-descriptor file cannot be written or resumed with these settings."""


def parse_pooling(pooling: str) -> Tuple[str, str]:
    stage, _, pool = pooling.partition("-")
    if stage not in STAGES or pool not in POOLS:
        choices = ", ".join(f"{s}-{p}" for s in STAGES for p in POOLS)
        raise ValueError(f"unknown pooling {pooling!r}; choose one of {choices}")
    return stage, pool


@torch.inference_mode()
def local_features(matcher, tensor: torch.Tensor, stage: str = "backbone") -> torch.Tensor:
    """(1, H, W) or (1, 1, H, W) image tensor in [0, 1] -> (L, C) float32 local features on the 1/8 grid.

    ``backbone``: the VGG 1/8 map. ``stack``: ``feat_c0`` of ``net.encode(image, image)`` (the layer stack
    has cross-image layers, so the image is paired with itself; this runs backbone and stack twice).
    """
    from .api import channels_last_pays, exact_fp32_matmuls

    image = tensor if tensor.ndim == 4 else tensor[None]
    image = image.to(matcher.device, torch.float32).contiguous(
        memory_format=channels_last_pays(matcher.device, matcher.precision))
    net = matcher.net
    with exact_fp32_matmuls(matcher.device, matcher.precision), matcher.autocast():
        if stage == "backbone":
            feats = net.backbone(image)["feats_c"]  # (1, C, h, w)
            tokens = feats.flatten(2)[0].transpose(0, 1)
        elif stage == "stack":
            tokens = net.encode(image, image)["feat_c0"][0]  # (h*w, C)
        else:
            raise ValueError(f"unknown stage {stage!r}; choose one of {', '.join(STAGES)}")
    return tokens.float()


def pool_features(tokens: torch.Tensor, pool: str = "mean") -> np.ndarray:
    """(L, C) local features -> (C,) float32 L2-normalised global descriptor."""
    tokens = tokens.float()
    if pool in ("mean", "mean-pow"):
        desc = torch.nn.functional.normalize(tokens, dim=-1).mean(0)
        if pool == "mean-pow":
            desc = desc.sign() * desc.abs().sqrt()
    elif pool == "gem":
        desc = tokens.clamp(min=1e-6).pow(GEM_P).mean(0).pow(1.0 / GEM_P)
    elif pool == "mac":
        desc = tokens.max(0).values
    else:
        raise ValueError(f"unknown pool {pool!r}; choose one of {', '.join(POOLS)}")
    desc = torch.nn.functional.normalize(desc, dim=0)
    if not torch.isfinite(desc).all():
        raise ValueError("non-finite global descriptor")
    return desc.cpu().numpy().astype(np.float32)


def describe(matcher, tensor: torch.Tensor, pooling: str = DEFAULT_POOLING) -> np.ndarray:
    """The global descriptor (C,) of one preprocessed image tensor."""
    stage, pool = parse_pooling(pooling)
    return pool_features(local_features(matcher, tensor, stage), pool)


def _fingerprint(matcher, pooling: str, resize_max: Optional[int]) -> str:
    weights = str(getattr(matcher, "weights", "?"))
    weights = weights if weights in ("random", "?") else Path(weights).name
    return json.dumps({"pooling": pooling, "variant": getattr(matcher, "variant", "?"), "weights": weights,
                       "resize_max": resize_max}, sort_keys=True)


def _stored_fingerprint(path: Path) -> Optional[str]:
    with h5py.File(str(path), "r", libver="latest") as fd:
        value = fd.attrs.get(FINGERPRINT_ATTR)
    return value.decode() if isinstance(value, bytes) else value


def _save(path: Path, batch: dict, fingerprint: str) -> None:
    """Append ``{name: descriptor}`` to ``path`` atomically (copy, append, fsync, rename)."""
    tmp = start_copy(path)
    with h5py.File(str(tmp), "a", libver="latest") as fd:
        fd.attrs[FINGERPRINT_ATTR] = fingerprint
        for name, desc in batch.items():
            if name in fd:
                del fd[name]
            fd.create_group(name).create_dataset(DATASET, data=desc)
    fsync_file(tmp)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def compute_global_descriptors(matcher, image_dir: Union[str, Path], names: Sequence[str],
                               output: Union[str, Path], resize_max: Optional[int] = 512,
                               overwrite: bool = False, pooling: str = DEFAULT_POOLING,
                               progress: bool = True, save_every: int = 32) -> Path:
    """Write an hloc global-descriptor file (``/<name>/global_descriptor`` float32 (D,), L2-normalised) for
    ``names`` (relative to ``image_dir``) from ``matcher``'s own features; returns ``output``.

    Names already in ``output`` are skipped (resume) unless ``overwrite``, which starts the file afresh. A file
    written with other settings (pooling, variant, weights, ``resize_max``) or by another tool (e.g. NetVLAD)
    is refused unless ``overwrite``. Errors name the image at fault.
    """
    from tqdm import tqdm

    parse_pooling(pooling)
    image_dir, output = Path(image_dir), Path(output)
    names = list(dict.fromkeys(names))
    for name in names:
        reason = check_name(name)
        if reason:
            raise ImageError(f"image name {name!r} cannot be stored in {output}: {reason}")
    fingerprint = _fingerprint(matcher, pooling, resize_max)
    done: set = set()
    if output.exists() and overwrite:
        output.unlink()
    elif output.exists():
        try:
            stored = _stored_fingerprint(output)
            done = set(names_with_dataset(output, DATASET))
        except OSError as err:
            raise RetrievalError(f"{output}: not a readable HDF5 file ({err}); pass overwrite=True to replace it") \
                from None
        if done and stored != fingerprint:
            what = f"settings {stored}" if stored else "another tool (no vmatcher settings recorded)"
            raise RetrievalError(f"{output} holds global descriptors of {what}, not {fingerprint}: "
                                 "pass overwrite=True to recompute them, or choose another output file")
    output.parent.mkdir(parents=True, exist_ok=True)
    todo = [n for n in names if n not in done]
    if len(todo) < len(names):
        logger.info("Skipping %d images already in %s.", len(names) - len(todo), output)
    if not todo:
        if not output.exists():
            _save(output, {}, fingerprint)
        return output
    stage, pool = parse_pooling(pooling)
    batch: dict = {}
    last = time.monotonic()
    try:
        for name in tqdm(todo, desc="global descriptors", disable=not progress, smoothing=0.1):
            prepared = load_and_preprocess(image_dir / name, resize_max, name=name)
            try:
                batch[name] = pool_features(local_features(matcher, prepared.tensor, stage), pool)
            except (RuntimeError, ValueError) as err:
                raise ImageError(f"{name}: global descriptor failed ({err})") from err
            if len(batch) >= save_every or time.monotonic() - last > 30.0:
                _save(output, batch, fingerprint)
                batch, last = {}, time.monotonic()
    finally:
        if batch or not output.exists():
            _save(output, batch, fingerprint)
    logger.info("Wrote global descriptors of %d images to %s.", len(todo), output)
    return output


def pairs_from_global(descriptors: Union[str, Path], output: Union[str, Path], num_matched: int,
                      names: Union[None, str, Path, Sequence[str]] = None) -> List[Pair]:
    """Symmetric top-``num_matched`` pairs among ``names`` (default: every image of ``descriptors``).

    Each image's ``num_matched`` most similar images (dot product, hloc's ranking via
    :func:`vmatcher_hloc.pairs.pairs_from_retrieval`'s code), united over all images: a pair appears once
    (in the order first retrieved), never as a self pair. Written with :func:`vmatcher_hloc.pairs.write_pairs`.
    """
    if num_matched < 1:
        raise ValueError(f"num_matched must be >= 1, got {num_matched}")
    all_names = names_with_dataset(Path(descriptors), DATASET)
    names = list(dict.fromkeys(_select(all_names, None, names)))
    ranked = _retrieve(descriptors, names, names, num_matched) if len(names) > 1 else {}
    seen, pairs = set(), []
    for q in names:
        for r in ranked.get(q, []):
            key = (q, r) if q < r else (r, q)
            if q != r and key not in seen:
                seen.add(key)
                pairs.append((q, r))
    return write_pairs(pairs, output)


__all__ = ["compute_global_descriptors", "pairs_from_global", "describe", "local_features", "pool_features",
           "DEFAULT_POOLING", "RetrievalError"]

"""Built-in global descriptors for image retrieval, from VMatcher's own features (no extra weights).

``vmatcher-hloc map --pairs retrieval:K`` needs one global descriptor per image. An hloc descriptor file
(NetVLAD, MegaLoc, ... : HDF5, ``/<image name>/global_descriptor`` (D,) float) is the better choice when one
exists; without one, :func:`compute_global_descriptors` writes a file in the same layout from the network's
1/8 features, and :func:`pairs_from_global` turns either kind of file into symmetric top-K pairs.

Pooling (``DEFAULT_POOLING`` = ``"backbone-gem"``): the VGG backbone's 1/8 feature map (256 channels,
post-ReLU), generalised-mean pooled over the image (GeM, p = 3), L2-normalised: 0.3-0.4 s per image at 512 px
on 2 CPU threads. Chosen by measurement (``python tools/retrieval_recall.py --stack``; shipped T weights, CPU,
resize_max 512). Ground truth: pairs with >= 20 verified SIFT matches (mutual NN + ratio 0.8, MAGSAC
fundamental matrix at 1 px; never-overlapping pairs reach at most 13). Recall@K = share of the GT pairs found
among the symmetric top-K pairs of :func:`pairs_from_global`:

===============================  =========  ==========  ========  =========  ============  ==============
pooling                          scenes@5   scenes@10   mixed@5   mixed@10   mixed prec@5  s/image
===============================  =========  ==========  ========  =========  ============  ==============
random descriptors               0.42       0.68        0.09      0.19       0.22          -
backbone-mean (of L2-normed)     0.51       0.78        0.42      0.62       0.60          0.4
**backbone-gem** (shipped)       0.53       0.77        0.46      0.68       0.62          0.4
backbone-mean-pow (signed sqrt)  0.52       0.78        0.43      0.62       0.60          0.4
backbone-mac (max)               0.56       0.81        0.49      0.73       0.61          0.4
stack-mean                       0.56       0.81        0.49      0.70       0.59          2.1
stack-gem                        0.57       0.84        0.50      0.74       0.60          2.1
VLAD-lite, k=16 (tool only)      0.53       0.77        0.50      0.71       0.76          0.4 + k-means
===============================  =========  ==========  ========  =========  ============  ==============

"scenes": the GT pairs of five scenes each retrieved alone (sacre_coeur 10 images / 32 GT pairs, sceaux_castle
11 / 45, phototourism 13 / 9, HoloLens office 32 / 15, 7-Scenes kitchen 29 / 176); "mixed": the same 95 images
retrieved together; "prec": share of the mixed retrieved pairs that show one scene. With 277 GT pairs,
differences under ~0.04 are noise. Backbone GeM, MAC and the stack poolings are within that of each other
and clearly above mean pooling on the mixed set; GeM is kept over MAC (equal on these scenes within noise,
and MAC misses 2 of 10 siblings on the synthetic crops of ``tests/test_retrieval.py``, GeM none). The
features after the Mamba/attention stack cost 5x more for no significant gain: the stack has cross-image
layers, so the image must be paired with itself (``net.encode(image, image)``: everything runs twice).
VLAD-lite needs a vocabulary fitted on the collection (and a centred GeM, fitted likewise, does not help
recall), so neither is shipped. An hloc NetVLAD/MegaLoc file, when available, is the better retrieval.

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
from .h5io import _fsync_dir, check_name, fsync_file, names_with_dataset, open_h5, start_copy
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
DEFAULT_POOLING = "backbone-gem"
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
    with open_h5(path) as fd:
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

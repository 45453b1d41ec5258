"""HPatches (the paper's protocol): image 1 of each sequence against images 2-6, ground truth ``H_1_k``.

Layout: ``DIR/<sequence>/{1..6}.ppm`` and ``DIR/<sequence>/H_1_{2..6}`` (the ``hpatches-sequences-release``
folder, or a folder holding it); ``i_*`` sequences change illumination, ``v_*`` viewpoint. The 8 large
sequences the literature leaves out are skipped by default (108 sequences, 540 pairs). Each image is read
as OpenCV grayscale / 255 and resized so its short side is 480 (the long side ``int`` of its ratio), both
sides floored to multiples of 8, by an antialiased bilinear resize; the homography is rescaled by
diag(sx, sy, 1) and keypoints stay in the resized pixels. Estimators: PoseLib and OpenCV RANSAC at 3 px on
the top 1024 matches by score; the error is the mean corner error, AUC at 3 / 5 / 10 px.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .common import EvalImage, EvalResult, EvaluationDataError, read_matrix, spread
from .homography import HomographyPair, evaluate_homography_pairs
from .matchers import PairMatcher
from .metrics import HOMOGRAPHY_METHODS

#: large sequences left out by D2-Net and the papers after it (the reference's ``ignore_scenes``)
IGNORED_SEQUENCES = ("i_contruction", "i_crownnight", "i_dc", "i_pencils", "i_whitebuilding", "v_artisans",
                     "v_astronautis", "v_talent")
SPLITS = {"i": "illumination", "v": "viewpoint"}


def find_sequences(root: str | os.PathLike) -> list[Path]:
    """The sequence folders (``i_*`` / ``v_*``) of an HPatches folder, sorted; an error names what is missing."""
    root = Path(root)
    if not root.is_dir():
        raise EvaluationDataError(f"HPatches folder not found: {root}")
    for base in (root, root / "hpatches-sequences-release"):
        seqs = sorted(p for p in base.iterdir() if p.is_dir() and p.name[:2] in ("i_", "v_")) if base.is_dir() else []
        if seqs:
            return seqs
    raise EvaluationDataError(f"{root}: no HPatches sequences (folders i_* / v_* with 1.ppm ... 6.ppm and H_1_k)")


def resize_short_side(gray: np.ndarray, short_side: int = 480, df: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The reference's HPatches resize of a uint8 image -> (float32 image in [0, 1], T = diag(sx, sy, 1))."""
    import torch

    h, w = gray.shape
    aspect = w / h
    if aspect >= 1.0:
        h_new, w_new = short_side, int(short_side * aspect)
    else:
        h_new, w_new = int(short_side / aspect), short_side
    h_new, w_new = h_new // df * df, w_new // df * df
    tensor = torch.from_numpy(gray.astype(np.float32) / 255.0)[None, None]
    resized = torch.nn.functional.interpolate(tensor, size=(h_new, w_new), mode="bilinear", align_corners=False,
                                              antialias=True)[0, 0].numpy()
    return np.ascontiguousarray(resized), np.diag([w_new / w, h_new / h, 1.0])


def _image(seq: Path, index: int) -> Path:
    for suffix in (".ppm", ".png", ".jpg"):
        if (seq / f"{index}{suffix}").is_file():
            return seq / f"{index}{suffix}"
    raise EvaluationDataError(f"HPatches sequence {seq}: image {index}.ppm not found")


def hpatches_pairs(root: str | os.PathLike, ignore_sequences: Sequence[str] = IGNORED_SEQUENCES,
                   alteration: str = "all", short_side: int = 480) -> list[HomographyPair]:
    """The pairs (1, k), k = 2..6, of every sequence; ``alteration`` "all", "i" or "v"."""
    from ..images import read_image

    if alteration not in ("all", "i", "v"):
        raise ValueError(f"alteration must be 'all', 'i' or 'v', got {alteration!r}")
    pairs = []
    for seq in find_sequences(root):
        if seq.name in ignore_sequences or (alteration != "all" and seq.name[0] != alteration):
            continue
        ref = _image(seq, 1)
        for k in range(2, 7):
            h_file = seq / f"H_1_{k}"
            H = read_matrix(h_file, (3, 3), f"HPatches sequence {seq}: homography file H_1_{k} not found",
                            "3x3 homography")
            target = _image(seq, k)

            def load(ref=ref, target=target, H=H):
                im0, T0 = resize_short_side(read_image(ref), short_side)
                im1, T1 = resize_short_side(read_image(target), short_side)
                return EvalImage(im0), EvalImage(im1), T1 @ H @ np.linalg.inv(T0), im0.shape

            pairs.append(HomographyPair(f"{seq.name}/1 {seq.name}/{k}", load,
                                        {"split": SPLITS[seq.name[0]], "sequence": seq.name}))
    if not pairs:
        raise EvaluationDataError(f"{root}: every HPatches sequence was left out (alteration {alteration!r})")
    return pairs


def evaluate_hpatches(root: str | os.PathLike, matchers: Mapping[str, PairMatcher],
                      estimators: Sequence[str] = HOMOGRAPHY_METHODS, threshold: float = 3.0, k: int | None = 1024,
                      ignore_sequences: Sequence[str] = IGNORED_SEQUENCES, alteration: str = "all",
                      short_side: int = 480, max_pairs: int | None = None, example: int | None = 0,
                      warmup: int = 1) -> EvalResult:
    """The HPatches protocol (module docstring) for each matcher; ``max_pairs``: that many, evenly spaced."""
    pairs = spread(hpatches_pairs(root, ignore_sequences, alteration, short_side), max_pairs)
    settings = {"data": str(root), "short_side": short_side, "ignored_sequences": list(ignore_sequences),
                "alteration": alteration}
    return evaluate_homography_pairs("HPatches", pairs, matchers, estimators, threshold, k, reference_corners=True,
                                     example=example, warmup=warmup, settings=settings)

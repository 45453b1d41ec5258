"""Homography evaluation of image pairs with a known homography (HPatches and synthetic warps share it).

Per pair and matcher: the top-k matches by score (all when fewer; fewer than 5: failure), mapped to the
ground truth's pixels, go to each estimator; the error is the mean corner error of image 0's corners
(:func:`~vmatcher_hloc.evaluation.metrics.corner_error`), infinite when the estimate fails.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .common import (EvalImage, EvalResult, TimedMatchers, check_estimators, error_summary, group_aucs, progress,
                     timing_summary)
from .matchers import PairMatcher
from .metrics import HOMOGRAPHY_METHODS, corner_error, estimate_homography, homography_inliers, top_k

HOMOGRAPHY_THRESHOLDS = (3.0, 5.0, 10.0)


@dataclass
class HomographyPair:
    """``load()`` -> (image 0, image 1, H mapping image 0's frame pixels to image 1's, (h, w) of image 0's
    frame: the corners scored). ``tags`` name the subsets of the pair (HPatches sequence and split)."""

    name: str
    load: Callable[[], tuple[EvalImage, EvalImage, np.ndarray, tuple[int, int]]]
    tags: dict[str, str] = field(default_factory=dict)


def evaluate_homography_pairs(protocol: str, pairs: Sequence[HomographyPair], matchers: Mapping[str, PairMatcher],
                              estimators: Sequence[str] = HOMOGRAPHY_METHODS, threshold: float = 3.0,
                              k: int | None = 1024, reference_corners: bool = False, example: int | None = 0,
                              warmup: int = 1, settings: dict | None = None) -> EvalResult:
    """Match every pair with every matcher and score the homographies (module docstring).

    ``threshold``: RANSAC reprojection threshold in pixels; ``k``: matches kept by score (None: all).
    ``reference_corners``: score OpenCV estimates on the corners (0, 0) ... (w - 1, h - 1) as the reference's
    OpenCV path does (PoseLib's always use (0, 0) ... (w, h))."""
    if not pairs:
        raise ValueError(f"{protocol}: no pairs to evaluate")
    check_estimators(estimators, HOMOGRAPHY_METHODS, "homography")
    timed = TimedMatchers(matchers, warmup)
    names = list(matchers)
    errors = {m: {e: [] for e in estimators} for m in names}
    seconds = {m: [] for m in names}
    counts = {m: [] for m in names}
    rows, io_seconds, kept, per_pair = [], 0.0, None, []
    for idx, pair in enumerate(pairs):
        start = time.perf_counter()
        view0, view1, H_gt, (h, w) = pair.load()
        io_seconds += time.perf_counter() - start
        if idx == example:
            kept = {"name": pair.name, "image0": view0.image, "image1": view1.image, "methods": {}}
        pair_errors: dict[str, dict[str, list[float]]] = {}
        for method in names:
            matches, dt = timed(method, view0.image, view1.image)
            seconds[method].append(dt)
            counts[method].append(len(matches))
            keep = top_k(matches.scores, len(matches), k)
            k0 = view0.to_frame(matches.keypoints0[keep])
            k1 = view1.to_frame(matches.keypoints1[keep])
            row = {"pair": pair.name, **pair.tags, "method": method, "matches": len(matches), "used": len(keep),
                   "match_s": dt}
            pair_errors[method] = {}
            for ei, est in enumerate(estimators):
                H = estimate_homography(k0, k1, None, threshold, len(k0) + 1, est)
                hw = (h - 1, w - 1) if reference_corners and est == "opencv" else (h, w)
                err = corner_error(H, H_gt, hw)
                inliers = homography_inliers(k0, k1, H, threshold)
                errors[method][est].append(err)
                pair_errors[method][est] = [err]
                row.update({f"{est}_corner_err": err, f"{est}_inliers": int(inliers.sum())})
                if kept is not None and idx == example and ei == 0:
                    kept["methods"][method] = (matches.keypoints0[keep], matches.keypoints1[keep], inliers)
            rows.append(row)
        per_pair.append(pair_errors)
        progress(protocol, idx, len(pairs))
    summary = {}
    for method in names:
        summary[method] = {**timing_summary(seconds[method], counts[method]), "estimators": {}}
        for est in estimators:
            summary[method]["estimators"][est] = error_summary(errors[method][est], HOMOGRAPHY_THRESHOLDS)
    groups = group_aucs([p.tags for p in pairs], per_pair, HOMOGRAPHY_THRESHOLDS)
    settings = {"estimators": list(estimators), "ransac_threshold_px": threshold, "top_k": k,
                "pairs": len(pairs), **(settings or {})}
    return EvalResult(protocol, "homography", HOMOGRAPHY_THRESHOLDS, "px", settings, summary, errors, rows, groups,
                      kept, io_seconds)

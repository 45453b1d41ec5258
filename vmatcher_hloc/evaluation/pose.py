"""Relative pose evaluation of image pairs with known intrinsics and poses (MegaDepth-1500, ScanNet-1500 and
any COLMAP model share it).

Per pair and matcher: the matches are mapped to the ground truth's pixels, the matching precision is the
share under the epipolar threshold, and each estimator runs ``eval_times`` times, each on a fresh seeded
permutation of the matches (the reference's protocol: RANSAC depends on the order); every run's
max(angular R, angular t) error enters the AUC, a failed run as infinity.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .common import (EvalImage, EvalResult, TimedMatchers, check_estimators, error_summary, group_aucs, progress,
                     timing_summary)
from .matchers import Matches, PairMatcher
from .metrics import (RELATIVE_POSE_METHODS, epipolar_precision, essential_from_pose, estimate_relative_pose,
                      relative_pose_error, symmetric_epipolar_distance)

POSE_THRESHOLDS = (5.0, 10.0, 20.0)


@dataclass
class PosePair:
    """Two images with pinhole intrinsics K0, K1 and the relative pose ``T_0to1`` (x1 = R x0 + t, 4x4).

    ``load(i)`` returns image ``i`` (0 or 1) as an :class:`EvalImage` whose ``to_frame`` maps keypoints
    into the pixels of its K. ``tags`` name the subsets the pair belongs to (e.g. ``{"scene": "0015"}``)."""

    name0: str
    name1: str
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    load: Callable[[int], EvalImage]
    tags: dict[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.name0} {self.name1}"


def evaluate_pose_pairs(protocol: str, pairs: Sequence[PosePair], matchers: Mapping[str, PairMatcher],
                        estimators: Sequence[str] = RELATIVE_POSE_METHODS, threshold: float = 2.0,
                        confidence: float = 0.99999, eval_times: int = 5, epipolar_threshold: float = 1e-4,
                        seed: int = 0, example: int | None = 0, warmup: int = 1,
                        settings: dict | None = None) -> EvalResult:
    """Match every pair with every matcher and score the relative poses (module docstring).

    ``threshold``: RANSAC threshold in pixels (PoseLib ``max_epipolar_error``; OpenCV's divided by the mean
    focal); ``example``: index of the pair kept for the match picture (None: none)."""
    import cv2

    if not pairs:
        raise ValueError(f"{protocol}: no pairs to evaluate")
    if eval_times < 1:
        raise ValueError(f"eval_times must be at least 1, got {eval_times}")
    check_estimators(estimators, RELATIVE_POSE_METHODS, "relative pose")
    timed = TimedMatchers(matchers, warmup)
    names = list(matchers)
    errors = {m: {e: [] for e in estimators} for m in names}
    epi = {m: [] for m in names}
    seconds = {m: [] for m in names}
    counts = {m: [] for m in names}
    rows, io_seconds, kept = [], 0.0, None
    per_pair_errors: list[dict[str, dict[str, list[float]]]] = []
    for idx, pair in enumerate(pairs):
        start = time.perf_counter()
        view0, view1 = pair.load(0), pair.load(1)
        io_seconds += time.perf_counter() - start
        E_gt = essential_from_pose(pair.T_0to1)
        if idx == example:
            kept = {"name": pair.name, "image0": view0.image, "image1": view1.image, "methods": {}}
        pair_errors: dict[str, dict[str, list[float]]] = {}
        for mi, method in enumerate(names):
            matches, dt = timed(method, view0.image, view1.image)
            k0, k1 = view0.to_frame(matches.keypoints0), view1.to_frame(matches.keypoints1)
            ok = np.isfinite(k0).all(1) & np.isfinite(k1).all(1)  # undistortion can fail far outside the image
            if not ok.all():
                matches = Matches(matches.keypoints0[ok], matches.keypoints1[ok], matches.scores[ok])
                k0, k1 = k0[ok], k1[ok]
            seconds[method].append(dt)
            counts[method].append(len(matches))
            epi_err = symmetric_epipolar_distance(k0, k1, E_gt, pair.K0, pair.K1)
            epi[method].append(epi_err)
            row = {"pair": pair.name, **pair.tags, "method": method, "matches": len(matches), "match_s": dt,
                   f"precision@{epipolar_threshold:.0e}": float(np.mean(epi_err < epipolar_threshold))
                   if len(epi_err) else 0.0}
            pair_errors[method] = {}
            for ei, est in enumerate(estimators):
                rng = np.random.default_rng([seed, idx, mi, ei])
                cv2.setRNGSeed(int(rng.integers(2 ** 31)))
                runs, first = [], None
                for run in range(eval_times):
                    perm = rng.permutation(len(k0))
                    pose = estimate_relative_pose(k0[perm], k1[perm], pair.K0, pair.K1, est, threshold, confidence)
                    if pose is None:
                        t_err = R_err = float("inf")
                    else:
                        t_err, R_err = relative_pose_error(pair.T_0to1, pose.R, pose.t)
                    runs.append(max(t_err, R_err))
                    if run == 0:
                        inliers = np.zeros(len(k0), bool)
                        if pose is not None:
                            inliers[perm] = pose.inliers
                        first = (R_err, t_err, inliers)
                errors[method][est] += runs
                pair_errors[method][est] = runs
                row.update({f"{est}_R_err": first[0], f"{est}_t_err": first[1], f"{est}_err": runs[0],
                            f"{est}_err_median": float(np.median(runs)), f"{est}_inliers": int(first[2].sum())})
                if kept is not None and idx == example and ei == 0:
                    kept["methods"][method] = (matches.keypoints0, matches.keypoints1, first[2])
            rows.append(row)
        per_pair_errors.append(pair_errors)
        progress(protocol, idx, len(pairs))
    summary = {}
    for method in names:
        summary[method] = {**timing_summary(seconds[method], counts[method]),
                           f"precision@{epipolar_threshold:.0e}": epipolar_precision(epi[method], epipolar_threshold),
                           "estimators": {}}
        for est in estimators:
            summary[method]["estimators"][est] = error_summary(errors[method][est], POSE_THRESHOLDS)
    groups = group_aucs([p.tags for p in pairs], per_pair_errors, POSE_THRESHOLDS)
    settings = {"estimators": list(estimators), "ransac_threshold_px": threshold, "ransac_confidence": confidence,
                "eval_times": eval_times, "epipolar_threshold": epipolar_threshold, "seed": seed,
                "pairs": len(pairs), **(settings or {})}
    return EvalResult(protocol, "pose", POSE_THRESHOLDS, "deg", settings, summary, errors, rows, groups, kept,
                      io_seconds)

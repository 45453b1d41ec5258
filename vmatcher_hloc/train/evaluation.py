"""Homography accuracy: corner error of an estimated homography and its AUC (HPatches protocol: the mean
distance of the image's four corners, AUC of its recall curve up to 3, 5 and 10 px)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np


_trapezoid = getattr(np, "trapezoid", None) or getattr(np, "trapz")


def corner_error(H_est: np.ndarray | None, H_gt: np.ndarray, hw: tuple[int, int]) -> float:
    """Mean distance of image 0's four corners warped by the estimate vs the ground truth (inf if none)."""
    if H_est is None or not np.all(np.isfinite(H_est)):
        return float("inf")
    h, w = hw
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64)

    def warp(H):
        p = corners @ np.asarray(H, np.float64).T
        return p[:, :2] / p[:, 2:]

    with np.errstate(all="ignore"):
        err = np.linalg.norm(warp(H_est) - warp(H_gt), axis=1).mean()
    return float(err) if np.isfinite(err) else float("inf")


def pose_auc(errors: Iterable[float], thresholds: Sequence[float] = (3, 5, 10)) -> list[float]:
    """Area under the recall-error curve up to each threshold, normalised (reference ``error_auc``)."""
    errors = np.sort(np.asarray(list(errors), np.float64))
    recall = (np.arange(len(errors)) + 1) / max(len(errors), 1)
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        e = np.concatenate([errors[:last], [t]])
        aucs.append(float(_trapezoid(r, x=e) / t))
    return aucs


def estimate_homography(kpts0: np.ndarray, kpts1: np.ndarray, scores: np.ndarray | None = None,
                        max_reproj_error: float = 3.0, top_k: int = 1024, method: str = "poselib") -> np.ndarray | None:
    """RANSAC homography from matches (top-``top_k`` by score); None with fewer than 5 matches."""
    kpts0, kpts1 = np.asarray(kpts0, np.float64), np.asarray(kpts1, np.float64)
    if scores is not None and len(kpts0) > top_k:
        keep = np.argsort(-np.asarray(scores))[:top_k]
        kpts0, kpts1 = kpts0[keep], kpts1[keep]
    if len(kpts0) < 5:
        return None
    if method == "poselib":
        import poselib

        H, info = poselib.estimate_homography(kpts0, kpts1, {"max_reproj_error": max_reproj_error})
        return None if H is None or int(info.get("num_inliers", 0)) < 4 else np.asarray(H)
    import cv2

    H, _ = cv2.findHomography(kpts0, kpts1, cv2.RANSAC, max_reproj_error, maxIters=10000, confidence=0.99999)
    return H

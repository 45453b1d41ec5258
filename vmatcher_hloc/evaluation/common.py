"""What every protocol shares: the images handed to the matchers, the result record, the timed match call."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import VMatcherError
from .matchers import Matches, PairMatcher

logger = logging.getLogger(__name__)

ESTIMATOR_LABELS = {"poselib": "PoseLib LO-RANSAC", "opencv": "OpenCV RANSAC"}


class EvaluationDataError(VMatcherError):
    """A benchmark folder, index file or model is missing, incomplete or inconsistent (the message names it)."""


def _identity(k: np.ndarray) -> np.ndarray:
    return k


@dataclass
class EvalImage:
    """One image as the matchers see it (float32 (H, W) in [0, 1], sides multiples of 8) and the map from
    their keypoints to the pixels the ground truth is expressed in (resizing, pixel convention, distortion)."""

    image: np.ndarray
    to_frame: Callable[[np.ndarray], np.ndarray] = _identity


@dataclass
class EvalResult:
    """Everything an evaluation measured. AUCs are fractions in [0, 1] (tables print percent).

    ``summary[method]``: mean matches, matching seconds per pair (the matcher call only, images already
    in memory) and per-estimator AUCs; ``errors[method][estimator]``: every error entering the AUC;
    ``pairs``: one row per (pair, method), the CSV; ``groups[tag][value][method][estimator]``: AUCs per
    subset (HPatches sequence and illumination / viewpoint split, pose scene); ``example``: one pair's
    images and, per method, keypoints (in the images' pixels) with their inlier mask.
    """

    protocol: str
    kind: str  # "pose" or "homography"
    thresholds: tuple[float, ...]
    unit: str  # "deg" or "px"
    settings: dict[str, Any]
    summary: dict[str, Any]
    errors: dict[str, dict[str, list[float]]]
    pairs: list[dict[str, Any]]
    groups: dict[str, dict[str, Any]] = field(default_factory=dict)
    example: dict[str, Any] | None = None
    io_seconds: float = 0.0

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of all numbers (errors as lists, inf as null)."""
        def clean(v: Any) -> Any:
            if isinstance(v, dict):
                return {str(k): clean(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            if isinstance(v, (np.floating, float)):
                return float(v) if np.isfinite(v) else None
            if isinstance(v, np.integer):
                return int(v)
            if isinstance(v, np.ndarray):
                return clean(v.tolist())
            return v

        return clean({"protocol": self.protocol, "kind": self.kind, "thresholds": list(self.thresholds),
                      "unit": self.unit, "settings": self.settings, "summary": self.summary,
                      "groups": self.groups, "io_seconds": self.io_seconds, "errors": self.errors,
                      "pairs": self.pairs})


class TimedMatchers:
    """Calls each matcher on a pair, once untimed first (warm-up: JIT kernels, allocator), then timed."""

    def __init__(self, matchers: Mapping[str, PairMatcher], warmup: int = 1):
        if not matchers:
            raise ValueError("an evaluation needs at least one matcher")
        self.matchers = dict(matchers)
        self.pending = {name: max(int(warmup), 0) for name in self.matchers}

    def __call__(self, name: str, image0: np.ndarray, image1: np.ndarray) -> tuple[Matches, float]:
        matcher = self.matchers[name]
        while self.pending[name] > 0:
            matcher(image0, image1)
            self.pending[name] -= 1
        start = time.perf_counter()
        matches = matcher(image0, image1)
        elapsed = time.perf_counter() - start
        if not isinstance(matches, Matches):
            matches = Matches(matches["keypoints0"], matches["keypoints1"], matches["scores"])
        return matches, elapsed


def auc_dict(aucs: list[float], thresholds: tuple[float, ...]) -> dict[str, float]:
    return {f"auc@{t:g}": float(a) for t, a in zip(thresholds, aucs)}


def error_summary(errors: Sequence[float], thresholds: tuple[float, ...]) -> dict[str, float]:
    """AUC at each threshold, failures (infinite errors) and the median error of one method + estimator."""
    from .metrics import pose_auc

    return {**auc_dict(pose_auc(list(errors), thresholds), thresholds),
            "failures": int(np.sum(~np.isfinite(errors))), "median_error": float(np.median(errors))}


def group_aucs(tags: Sequence[Mapping[str, str]], per_pair: Sequence[Mapping[str, Mapping[str, list[float]]]],
               thresholds: tuple[float, ...], min_values: int = 2) -> dict[str, dict[str, Any]]:
    """AUCs per subset: ``{tag: {value: {"pairs": n, "methods": {method: {estimator: aucs}}}}}`` for each tag
    with at least ``min_values`` values; ``per_pair[i][method][estimator]`` are pair i's errors."""
    from .metrics import pose_auc

    groups: dict[str, dict[str, Any]] = {}
    for tag in sorted({t for d in tags for t in d}):
        values = sorted({d.get(tag, "") for d in tags})
        if len(values) < min_values:
            continue
        groups[tag] = {}
        for value in values:
            idx = [i for i, d in enumerate(tags) if d.get(tag, "") == value]
            methods = {m: {e: auc_dict(pose_auc([x for i in idx for x in per_pair[i][m][e]], thresholds), thresholds)
                           for e in per_pair[idx[0]][m]} for m in per_pair[idx[0]]}
            groups[tag][value] = {"pairs": len(idx), "methods": methods}
    return groups


def timing_summary(seconds: list[float], matches: list[int]) -> dict[str, float]:
    return {"pairs": len(seconds), "matches_mean": float(np.mean(matches)) if matches else 0.0,
            "match_s_mean": float(np.mean(seconds)) if seconds else 0.0,
            "match_s_median": float(np.median(seconds)) if seconds else 0.0}


def read_matrix(path: Path, shape: tuple[int, ...], missing: str, kind: str) -> np.ndarray:
    """The matrix of a text file (``np.loadtxt``) as ``shape``: EvaluationDataError ``missing`` when the file
    is absent, or naming the file when it does not hold a ``kind``."""
    if not path.is_file():
        raise EvaluationDataError(missing)
    try:
        return np.loadtxt(path).reshape(shape)
    except ValueError as err:
        raise EvaluationDataError(f"{path}: not a {kind} ({err})") from None


def check_estimators(estimators: Sequence[str], known: Sequence[str], kind: str) -> None:
    """ValueError naming the first estimator not in ``known`` (``kind``: what they estimate)."""
    for est in estimators:
        if est not in known:
            raise ValueError(f"unknown {kind} estimator {est!r}: one of {', '.join(known)}")


def spread(items: Sequence[Any], count: int | None) -> list[Any]:
    """At most ``count`` items, evenly spaced over the sequence (all when ``count`` is None or larger)."""
    items = list(items)
    if count is None or count >= len(items):
        return items
    if count <= 0:
        raise ValueError(f"the number of pairs must be positive, got {count}")
    return [items[i] for i in np.linspace(0, len(items) - 1, count).round().astype(int)]


def progress(protocol: str, i: int, total: int, every: int = 10) -> None:
    if (i + 1) % every == 0 or i + 1 == total:
        logger.info("%s: %d / %d pairs", protocol, i + 1, total)

"""ScanNet-1500 (the paper's protocol): 1500 indoor pairs from the standard ``test.npz`` and ``intrinsics.npz``.

Layout: ``DIR/scene<id>_<sub>/color/<stem>.jpg`` and ``DIR/scene<id>_<sub>/pose/<stem>.txt`` (camera-to-world
4x4; ``depth/<stem>.png`` in mm is not read: the metrics need none); ``test.npz`` (key ``name``: rows
scene id, sub-scene id, stem 0, stem 1) and ``intrinsics.npz`` (key ``scene<id>_<sub>``: 3x3 K) are given
with ``pairs_npz`` / ``intrinsics`` or found in ``DIR``.

Each image: OpenCV grayscale resized to 640 x 480 (bilinear); K applies to those pixels unchanged. PoseLib
LO-RANSAC relative pose at 2 px (and OpenCV RANSAC on E), 5 runs per pair, AUC@5/10/20 of
max(angular R, angular t); matching precision at epipolar distance 5e-4. Coarse threshold 0.05 (Opt 5).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from .common import EvalImage, EvalResult, EvaluationDataError, read_matrix, spread
from .matchers import PairMatcher
from .metrics import RELATIVE_POSE_METHODS
from .pose import PosePair, evaluate_pose_pairs

SIZE = (640, 480)  # (w, h)


def _load_npz(path: Path, what: str) -> dict:
    if not path.is_file():
        raise EvaluationDataError(f"ScanNet {what} not found: {path}")
    try:
        with np.load(path, allow_pickle=True) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise EvaluationDataError(f"cannot read ScanNet {what} {path}: {err}") from None


def read_pose(path: Path) -> np.ndarray:
    """World-to-camera 4x4 from a ScanNet camera-to-world pose file."""
    return np.linalg.inv(read_matrix(path, (4, 4), f"ScanNet pose file not found: {path}", "4x4 pose"))


def scannet_pairs(root: str | os.PathLike, pairs_npz: str | os.PathLike | None = None,
                  intrinsics: str | os.PathLike | None = None, size: tuple[int, int] = SIZE) -> list[PosePair]:
    """The pairs of ``test.npz`` with K from ``intrinsics.npz`` and relative poses from the pose files."""
    from ..images import read_image

    root = Path(root)
    names = _load_npz(Path(pairs_npz) if pairs_npz else root / "test.npz", "pairs file")
    Ks = _load_npz(Path(intrinsics) if intrinsics else root / "intrinsics.npz", "intrinsics file")
    if "name" not in names:
        raise EvaluationDataError(f"ScanNet pairs file {pairs_npz or root / 'test.npz'} lacks the key 'name'")
    pairs = []
    for scene_id, sub_id, stem0, stem1 in np.asarray(names["name"]).reshape(-1, 4):
        scene = f"scene{int(scene_id):04d}_{int(sub_id):02d}"
        if scene not in Ks:
            raise EvaluationDataError(f"ScanNet intrinsics file has no entry {scene!r}")
        K = np.asarray(Ks[scene], np.float64).reshape(3, 3)
        stems = (str(stem0), str(stem1))
        paths = tuple(root / scene / "color" / f"{s}.jpg" for s in stems)
        for p in paths:
            if not p.is_file():
                raise EvaluationDataError(f"ScanNet image not found: {p} (is --data the scannet_test_1500 folder?)")
        T0, T1 = (read_pose(root / scene / "pose" / f"{s}.txt") for s in stems)

        def load(i: int, paths=paths) -> EvalImage:
            return EvalImage(cv2.resize(read_image(paths[i]), size).astype(np.float32) / 255.0)

        pairs.append(PosePair(f"{scene}/color/{stems[0]}.jpg", f"{scene}/color/{stems[1]}.jpg", K, K,
                              T1 @ np.linalg.inv(T0), load, {"scene": scene}))
    if not pairs:
        raise EvaluationDataError(f"ScanNet pairs file {pairs_npz or root / 'test.npz'} holds no pairs")
    return pairs


def evaluate_scannet1500(root: str | os.PathLike, matchers: Mapping[str, PairMatcher],
                         pairs_npz: str | os.PathLike | None = None, intrinsics: str | os.PathLike | None = None,
                         estimators: Sequence[str] = RELATIVE_POSE_METHODS, threshold: float = 2.0,
                         eval_times: int = 5, epipolar_threshold: float = 5e-4, max_pairs: int | None = None,
                         seed: int = 0, example: int | None = 0, warmup: int = 1) -> EvalResult:
    """The ScanNet-1500 protocol (module docstring) for each matcher; ``max_pairs``: that many, evenly spaced."""
    pairs = spread(scannet_pairs(root, pairs_npz, intrinsics), max_pairs)
    return evaluate_pose_pairs("ScanNet-1500", pairs, matchers, estimators, threshold, eval_times=eval_times,
                               epipolar_threshold=epipolar_threshold, seed=seed, example=example, warmup=warmup,
                               settings={"data": str(root), "size": list(SIZE)})

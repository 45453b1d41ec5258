"""``vmatcher-hloc demo``, offline with the shipped weights:

1. match the Middlebury motorcycle stereo pair shipped with scikit-image and score the matches against its
   ground-truth disparity (x_right = x_left - d; invalid pixels are +inf), drawing them;
2. map a synthetic scene (:mod:`vmatcher_hloc.synthetic`) into a COLMAP model, align it to the ground truth
   and report registered images and pose errors, with a picture of the reconstruction.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


def stereo_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left RGB, right RGB, disparity of the left image) from scikit-image's bundled data."""
    from skimage.data import stereo_motorcycle

    return stereo_motorcycle()


def disparity_errors(kpts0: np.ndarray, kpts1: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """Distance (px) of each right keypoint from (x0 - d(x0, y0), y0); NaN where no valid GT.

    d is interpolated bilinearly at the left keypoint; any invalid (+inf) neighbour makes it NaN.
    """
    from scipy.ndimage import map_coordinates

    d = disparity.astype(np.float64)
    d[~np.isfinite(d)] = np.nan
    coords = np.stack([kpts0[:, 1], kpts0[:, 0]]).astype(np.float64)  # (row, col)
    d_at = map_coordinates(d, coords, order=1, mode="constant", cval=np.nan) if len(kpts0) else np.zeros(0)
    expected = np.stack([kpts0[:, 0] - d_at, kpts0[:, 1]], axis=1)
    return np.linalg.norm(kpts1 - expected, axis=1)


def evaluate(result: dict[str, Any], disparity: np.ndarray) -> dict[str, float]:
    errors = disparity_errors(result["keypoints0"], result["keypoints1"], disparity)
    valid = np.isfinite(errors)
    n_valid = int(valid.sum())
    return {
        "matches": len(errors), "with_gt": n_valid,
        "within_1/3px": float((errors[valid] < 1 / 3).mean()) if n_valid else float("nan"),
        "within_1px": float((errors[valid] <= 1).mean()) if n_valid else float("nan"),
        "within_3px": float((errors[valid] <= 3).mean()) if n_valid else float("nan"),
        "median_error_px": float(np.median(errors[valid])) if n_valid else float("nan"),
        "errors": errors,
    }


#: the demo's synthetic scene: small enough to map in well under a minute on two cores
DEMO_SCENE = dict(num_views=6, image_size=(480, 360), seed=0)


def map_synthetic_scene(outputs: Path, variant: str, weights: str, precision: str = "auto",
                        device: str = "auto") -> dict[str, Any]:
    """Render the demo scene, map it with ``vmatcher-hloc map``'s pipeline and compare with the ground truth.

    The map is made afresh on every run (``outputs/map`` is cleared), so the printed times are those of a
    whole run and other weights never meet the matches of a previous one.
    """
    import shutil

    import pycolmap

    from .matching import get_conf
    from .sfm.alignment import align_and_compare
    from .sfm.mapping import map_images
    from .synthetic import make_scene

    scene = make_scene(**DEMO_SCENE)
    files = scene.write(Path(outputs) / "scene")
    conf = get_conf("vmatcher_mapping")
    conf["model"].update(variant=variant, weights=weights, precision=precision, device=device)
    shutil.rmtree(Path(outputs) / "map", ignore_errors=True)
    summary = map_images(files.images, Path(outputs) / "map", pairs="exhaustive", conf=conf, viz=True)
    if summary["model"] is not None:
        summary["gt"] = align_and_compare(pycolmap.Reconstruction(summary["model"]),
                                          pycolmap.Reconstruction(str(files.gt_model)))
    return summary


def print_map_report(summary: dict[str, Any]) -> None:
    from .sfm.mapping import format_summary

    print(f"Synthetic scene ({DEMO_SCENE['num_views']} views, {DEMO_SCENE['image_size'][0]}x"
          f"{DEMO_SCENE['image_size'][1]} px, exhaustive pairs) mapped with the same model:")
    print("  " + format_summary(summary).replace("\n", "\n  "))
    if "gt" in summary:
        gt = summary["gt"]
        print(f"  against ground truth (aligned by a similarity): median rotation error "
              f"{gt['median_rotation_error_deg']:.3f} deg, median position error "
              f"{100 * gt['median_centre_error'] / gt['scene_size']:.2f} % of the scene size")


def run_demo(matcher, resize_max: int | None = None, resize_force: bool = False,
             out: Path = Path("demo_matches.png")) -> int:
    """Match the motorcycle pair with ``matcher``, print its accuracy against ground truth, draw the matches."""
    from .viz import draw_matches, write_image

    left, right, disparity = stereo_pair()
    matcher.match(left, right, resize_max, resize_force)  # warm-up: JIT kernels, allocator
    result = matcher.match(left, right, resize_max, resize_force)
    stats = evaluate(result, disparity)
    errors = stats.pop("errors")
    print(f"Middlebury motorcycle (scikit-image), {left.shape[1]}x{left.shape[0]} px, VMatcher-{matcher.variant}, "
          f"weights: {matcher.weights}, precision {matcher.precision} on {matcher.device}, "
          f"sub-pixel refinement: {matcher.net.config.fine.subpixel}")
    if result["processed_sizes"][0] != result["sizes"][0]:
        w, h = result["processed_sizes"][0]
        how = (f"--resize-max {resize_max}{' --resize-force' if resize_force else ''}"
               if resize_max else "sides floored to multiples of 8")
        print(f"  matched at {w}x{h} px ({how}); keypoints mapped back to the original")
    print(f"  matches: {stats['matches']}  (with valid GT disparity: {stats['with_gt']})")
    print(f"  time: {result['time'] * 1000:.0f} ms per pair (network forward, after one warm-up run)")
    print(f"  within 1/3 px of GT: {stats['within_1/3px']:.1%}   within 1 px: {stats['within_1px']:.1%}   "
          f"within 3 px: {stats['within_3px']:.1%}   "
          f"median error: {stats['median_error_px']:.2f} px")
    if matcher.weights == "random":
        print("  NOTE: random weights - these numbers only show the plumbing works.")
    correct = np.where(np.isfinite(errors), errors <= 3, False)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image(out, draw_matches(left, right, result["keypoints0"], result["keypoints1"], correct, max_lines=300))
    print(f"  picture ({min(300, len(errors))} of the matches; green: within 3 px of GT, red: wrong or no GT): {out}")
    return 0

"""The acceptance checks for shipping VMatcher-T weights: each weights file against OpenCV SIFT on held-out data.

1. **Homographies, <= 45 deg and <= 2.5x**: seeded homographies of the held-out photos (phototourism St Paul's
   and US Capitol, scikit-image coffee / chelsea / astronaut: the trainer's holdout), each view rotated by up to
   22.5 deg and zoomed within [1/sqrt(2.5), sqrt(2.5)], so pairs differ by up to 45 deg and 2.5x;
   OpenCV RANSAC 3 px on the top 1024 matches, corner-error AUC@3/5/10 px (``eval homography-folder``).
2. **The same up to 180 deg with the rotation search**: views rotated by up to 90 deg each, VMatcher with
   ``rotations=[0, 90, 180, 270]`` (``--search-angles``, e.g. ``0 45 90 135 180 225 270 315``); SIFT as it is
   (rotation-invariant).
3. **Relative pose on a wide-baseline scene** (``--pose-scene``, default the sacre_coeur photos) against
   pycolmap's SIFT reconstruction of it (built on first use under ``--work``): every pair sharing 20 points,
   long side 1024, PoseLib LO-RANSAC 2 px, 5 runs per pair, AUC@5/10/20 deg (``eval colmap-pairs``). Caveats:
   SIFT's own model is the ground truth (which favours SIFT), and the sacre_coeur photos were among the
   homography training photos (single-photo warps, never pairs).

A check is met when VMatcher's AUCs are at least SIFT's at every threshold. The mapping check (``map`` on
sacre_coeur registers all images with at least SIFT's points) is ``bench_mapping.py``.

    python benchmarks/bench_weights.py --photos ../shared/data [--weights shipped CANDIDATE.pt ...] \\
        [--pairs 60] [--pose-scene DIR] [--checks zoom rotation pose] [--work /tmp/bench_weights]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from vmatcher_hloc import evaluation as E  # noqa: E402
from vmatcher_hloc import load_model  # noqa: E402
from vmatcher_hloc.rotation import parse_rotations  # noqa: E402

HELD_OUT_PHOTOS = ("st_pauls_cathedral_*", "united_states_capitol_*")
HELD_OUT_SKIMAGE = ("skimage:coffee", "skimage:chelsea", "skimage:astronaut")
ZOOM_PER_VIEW = math.sqrt(2.5)
ROTATIONS = (0, 90, 180, 270)
CHECKS = ("zoom", "rotation", "pose")


def held_out_images(photos: Path) -> list[str]:
    found = sorted(str(p) for pattern in HELD_OUT_PHOTOS for p in (photos / "phototourism").glob(pattern))
    if not found:
        raise SystemExit(f"no held-out phototourism photos ({', '.join(HELD_OUT_PHOTOS)}) in {photos}/phototourism")
    return found + list(HELD_OUT_SKIMAGE)


def sift_model(scene: Path, work: Path) -> Path:
    """pycolmap's SIFT reconstruction of the scene (extract, exhaustive matching, incremental mapping)."""
    import pycolmap

    out = work / f"{scene.name}_sift"
    model = out / "models" / "0"
    if not (model / "images.bin").exists():
        out.mkdir(parents=True, exist_ok=True)
        names = sorted(p.name for p in scene.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        pycolmap.extract_features(out / "database.db", scene, image_names=names)
        pycolmap.match_exhaustive(out / "database.db")
        pycolmap.incremental_mapping(out / "database.db", scene, out / "models")
    return model


def aucs(result: E.EvalResult, method: str, estimator: str) -> list[float]:
    auc = result.summary[method]["estimators"][estimator]
    return [100 * auc[f"auc@{t:g}"] for t in result.thresholds]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--photos", type=Path, required=True, help="the shared photo folder (phototourism/ ...)")
    parser.add_argument("--weights", nargs="+", default=["shipped"], help="VMatcher-T weights: shipped or paths")
    parser.add_argument("--pairs", type=int, default=60, help="homography pairs per check (default 60)")
    parser.add_argument("--pose-scene", type=Path, default=None,
                        help="wide-baseline image folder (default PHOTOS/sacre_coeur/mapping)")
    parser.add_argument("--checks", nargs="+", choices=CHECKS, default=list(CHECKS),
                        help="which checks to run (default all): zoom = 1, rotation = 2, pose = 3")
    parser.add_argument("--search-angles", type=float, nargs="+", default=list(ROTATIONS),
                        help="the rotation search of check 2 (default 0 90 180 270)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_weights"), help="SIFT models and reports")
    args = parser.parse_args()
    images = held_out_images(args.photos)
    homography_checks = {"zoom": ("homographies <= 45 deg, <= 2.5x", dict(max_angle=22.5), (0,)),
                         "rotation": ("homographies <= 180 deg, <= 2.5x, rotation search", dict(max_angle=90.0),
                                      tuple(args.search_angles))}
    rows = []
    for title, geometry, rotations in (check for key, check in homography_checks.items() if key in args.checks):
        matchers = {w: E.VMatcherPairs(load_model("T", w, "cpu", "fp32", rotations=list(rotations)))
                    for w in args.weights}
        result = E.evaluate_homography_folder(images, {**matchers, "SIFT": E.SiftPairs()}, args.pairs,
                                              (256, 256), 777, max_zoom=ZOOM_PER_VIEW, estimators=("opencv",),
                                              **geometry)
        if len(rotations) > 1:
            title += f" {list(parse_rotations(rotations))}"
        E.write_report(result, args.work / title.split(",")[0].replace(" ", "_").replace("<=", "le"))
        rows += [(title, w, aucs(result, w, "opencv"), aucs(result, "SIFT", "opencv")) for w in args.weights]
    if "pose" in args.checks:
        scene = args.pose_scene or args.photos / "sacre_coeur" / "mapping"
        model = sift_model(scene, args.work)
        matchers = {w: E.VMatcherPairs(load_model("T", w, "cpu", "fp32")) for w in args.weights}
        result = E.evaluate_colmap_pairs(model, scene, {**matchers, "SIFT": E.SiftPairs()}, min_covisible=20,
                                         resize=1024, estimators=("poselib",))
        E.write_report(result, args.work / f"pose_{scene.name}")
        rows += [(f"relative pose, {scene.parent.name}/{scene.name} (SIFT-SfM poses)", w,
                  aucs(result, w, "poselib"), aucs(result, "SIFT", "poselib")) for w in args.weights]
    print("\n| check | weights | VMatcher-T AUC | SIFT AUC | met |\n|---|---|---|---|---|")
    for title, weights, ours, sift in rows:
        met = all(a >= b for a, b in zip(ours, sift))
        print(f"| {title} | {weights} | {' / '.join(f'{a:.1f}' for a in ours)} | "
              f"{' / '.join(f'{b:.1f}' for b in sift)} | {'yes' if met else 'no'} |")
    (args.work / "acceptance.json").write_text(json.dumps(
        [{"check": t, "weights": w, "vmatcher": o, "sift": s} for t, w, o, s in rows], indent=1))


if __name__ == "__main__":
    main()

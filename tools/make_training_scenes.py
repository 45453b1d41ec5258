"""Write depth-supervised training scenes (MegaDepth layout) from posed RGB-D folders, synthetic scenes and
photo collections made into pseudo ground truth by pycolmap's SIFT SfM.

    python tools/make_training_scenes.py --out runs/scenes --depth-posed DATA/depth_posed --synthetic 16
    python tools/make_training_scenes.py --out runs/sfm_scenes --sfm "sceaux=DATA/sceaux_castle/*.jpg" \
        "maupertuis=DATA/kapture_samples/maupertuis_openMVG/images/*.jpg"

Writes OUT/<scene>/{images,depths}/ and OUT/index/<scene>.npz (see ``vmatcher_hloc.train.scenes``), and prints
the pairs per overlap bin of each scene. Sparse-depth folders (LiDAR) are splatted; 7-Scenes depth is
registered to its colour camera. ``--sfm NAME=GLOB`` runs SIFT extraction, exhaustive matching and incremental
mapping on the matched photos (pycolmap's default camera mode), undistorts the largest model to
pinhole cameras and supervises at its 3-D points (``vmatcher_hloc.train.scenes.sfm_frames``). ``--densify
WEIGHTS`` adds the points that VMatcher-T's dense matches (exhaustive pairs, ``vmatcher_mapping`` conf) give when
triangulated at the SIFT poses (``vmatcher_hloc.sfm.triangulation``, epipolar check from the known poses): more
of each image gets ground truth, and only where the SIFT poses confirm the match.
"""

from __future__ import annotations

import argparse
import glob
import logging
import os
from pathlib import Path

import numpy as np

from vmatcher_hloc.synthetic import make_scene
from vmatcher_hloc.train.scenes import depth_posed_frames, overlap_histogram, sfm_frames, synthetic_frames, write_scene


def sift_sfm(pattern: str, work: Path) -> Path | None:
    """pycolmap's SIFT SfM of the photos matching ``pattern``, largest model undistorted into ``work/undistorted``
    (None, with a warning, when SIFT finds no model: such a collection yields no pseudo ground truth)."""
    import pycolmap

    paths = sorted(Path(p).resolve() for p in glob.glob(pattern))
    if len(paths) < 2:
        raise SystemExit(f"--sfm {pattern}: needs at least 2 photos, found {len(paths)}")
    root = Path(os.path.commonpath([p.parent for p in paths]))
    names = [str(p.relative_to(root)) for p in paths]
    undistorted = work / "undistorted"
    if (undistorted / "sparse" / "images.bin").exists():
        return undistorted
    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    database.unlink(missing_ok=True)
    pycolmap.extract_features(database, root, image_names=names)
    pycolmap.match_exhaustive(database)
    models = pycolmap.incremental_mapping(database, root, work / "sparse")
    if not models:
        logging.warning("--sfm %s: SIFT SfM found no model; skipped", pattern)
        return None
    largest = max(models.values(), key=lambda m: m.num_reg_images())
    (work / "largest").mkdir(exist_ok=True)
    largest.write(work / "largest")
    logging.info("%s: %d / %d photos registered, %d points", pattern, largest.num_reg_images(), len(paths),
                 largest.num_points3D())
    pycolmap.undistort_images(undistorted, work / "largest", root)
    return undistorted


def densify(undistorted: Path, work: Path, weights: str, resize_max: int) -> Path:
    """The network's matches of ``undistorted``'s images triangulated at its poses, into ``work/sfm``."""
    from vmatcher_hloc.matching import get_conf, main as match_dense
    from vmatcher_hloc.pairs import pairs_from_exhaustive
    from vmatcher_hloc.sfm import triangulation

    model_dir = work / "sfm"
    if (model_dir / "points3D.bin").exists():
        return model_dir
    work.mkdir(parents=True, exist_ok=True)
    pairs = work / "pairs-exhaustive.txt"
    pairs_from_exhaustive(pairs, image_dir=undistorted / "images")
    conf = get_conf("vmatcher_mapping")
    conf["model"].update(variant="T", weights=weights)
    conf["preprocessing"]["resize_max"] = resize_max
    features, matches = match_dense(conf, pairs, undistorted / "images", work)
    rec = triangulation.main(model_dir, undistorted / "sparse", undistorted / "images", pairs, features, matches)
    logging.info("%s: %d points triangulated from the network's matches", work, rec.num_points3D())
    return model_dir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--depth-posed", type=Path, help="folder of RGB-D sequence folders with meta.npz")
    parser.add_argument("--exclude", nargs="*", default=[], help="sequence folders to leave out (held out)")
    parser.add_argument("--sfm", nargs="*", default=[], metavar="NAME=GLOB",
                        help="photo collections to make into SIFT-SfM pseudo ground truth (quote the glob)")
    parser.add_argument("--sfm-splat", type=int, default=3, help="splat radius of SfM points, output pixels")
    parser.add_argument("--sfm-max-edge", type=float, default=24.0,
                        help="interpolate SfM depth over triangles with edges up to this (output pixels; 0: off)")
    parser.add_argument("--densify", metavar="WEIGHTS",
                        help="also triangulate VMatcher-T's matches at the SIFT poses (weights: shipped or a path)")
    parser.add_argument("--densify-resize", type=int, default=1024, help="long side for --densify's matching")
    parser.add_argument("--synthetic", type=int, default=0, help="number of synthetic scenes")
    parser.add_argument("--views", type=int, default=10, help="views per synthetic scene")
    parser.add_argument("--max-side", type=int, default=640)
    parser.add_argument("--max-pairs", type=int, default=400, help="pairs kept per scene (seeded subset)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    written = []
    if args.depth_posed:
        for folder in sorted(p for p in args.depth_posed.iterdir() if (p / "meta.npz").exists()):
            if folder.name in args.exclude:
                continue
            sparse = "ddad" in folder.name  # LiDAR: a few thousand points per image
            frames = depth_posed_frames(folder, args.max_side, splat_radius=4 if sparse else 0,
                                        register_7scenes=folder.name.startswith("7scenes"))
            written.append(write_scene(frames, args.out, folder.name, min_overlap=0.05 if sparse else 0.1,
                                       max_pairs=args.max_pairs, seed=args.seed))
    for item in args.sfm:
        name, sep, pattern = item.partition("=")
        if not sep or not name or not pattern:
            raise SystemExit(f"--sfm {item!r}: expected NAME=GLOB")
        undistorted = sift_sfm(pattern, args.out / "sfm_work" / name)
        if undistorted is None:
            continue
        extra = ([densify(undistorted, args.out / "sfm_work" / name / "densified", args.densify,
                          args.densify_resize)] if args.densify else [])
        frames = sfm_frames(undistorted / "sparse", undistorted / "images", args.max_side, args.sfm_splat,
                            args.sfm_max_edge, extra_models=extra)
        written.append(write_scene(frames, args.out, f"sfm_{name}", min_overlap=0.05, max_overlap=1.0,
                                   max_pairs=args.max_pairs, seed=args.seed, sparse=True))
    rng = np.random.default_rng(args.seed)
    for k in range(args.synthetic):
        scene = make_scene(num_views=args.views, image_size=(args.max_side, args.max_side * 3 // 4),
                           focal=float(rng.uniform(0.6, 1.2)) * args.max_side,
                           arc_deg=float(rng.uniform(40, 140)), distance=float(rng.uniform(5, 9)),
                           rotation_jitter_deg=float(rng.uniform(2, 15)), num_boxes=int(rng.integers(2, 7)),
                           photometric=float(rng.uniform(0.0, 0.5)), seed=1000 + args.seed * 100 + k)
        written.append(write_scene(synthetic_frames(scene), args.out, f"synthetic_{k:03d}",
                                   max_pairs=args.max_pairs, seed=args.seed))
    for path in written:
        print(path.stem, overlap_histogram(path))


if __name__ == "__main__":
    main()

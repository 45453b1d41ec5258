"""``vmatcher-hloc``: the command line. All argument parsing lives here; commands call the package API.

Errors that are the user's fault (bad file, bad image, wrong checkpoint, no weights offline) are printed as one
line with exit code 2, never as a traceback (``-v`` shows the traceback).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import VMatcherError
from .precision import PRECISIONS
from .registry import DEFAULT_VARIANT, DEFAULT_WEIGHTS, MODELS

if TYPE_CHECKING:
    from .matching.executors import RayExecutor

MODEL_VARIANTS = list(MODELS)


# ---------------------------------------------------------------------------------------------------
# shared arguments


def add_model_arguments(parser: argparse.ArgumentParser, variant: str | None = None,
                        weights: str = DEFAULT_WEIGHTS) -> None:
    default = variant or f"{DEFAULT_VARIANT}, or the checkpoint's for a path"
    parser.add_argument("--variant", default=variant, type=_variant,
                        help=f"model variant: {', '.join(MODEL_VARIANTS)} (default {default})")
    parser.add_argument("--weights", default=weights,
                        help=f"official (download + cache), shipped (inside the package, offline), random, or a "
                             f"checkpoint path (default {weights})")
    parser.add_argument("--opt", action="store_true", help="Opt coarse matching (thresholded logits)")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    parser.add_argument("--subpixel", choices=("reference", "softargmax"),
                        help="sub-pixel refinement (default: the one the weights record, else reference)")
    parser.add_argument("--device", default="auto")


def _variant(value: str) -> str:
    from .registry import get_model

    try:
        return get_model(value).variant
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_resize_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--resize-max", type=int, default=None, help="resize so the long side is at most this")
    parser.add_argument("--resize-force", action="store_true",
                        help="resize the long side to exactly --resize-max, enlarging too (more precise, slower)")


def _angle(text: str) -> int | float:
    value = float(text)
    return int(value) if value.is_integer() else value


def add_rotations_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rotations", type=_angle, nargs="+", default=None, metavar="DEG",
                        help="rotation search: also match the second image turned by these angles (e.g. 0 90 180 "
                             "270, exact; 0 45 ... 315 for any rotation, resampled) and keep the best turn; one "
                             "forward per angle (default off)")


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                        help="run the dense pass on a Ray cluster (pip install vmatcher-hloc[ray])")
    parser.add_argument("--ray-workers", type=int, default=None, metavar="N",
                        help="Ray workers (default: one per GPU of the cluster, else one per CPU)")
    parser.add_argument("--ray-send-images", action="store_true",
                        help="send the images to the workers as bytes (no shared file system)")


def executor_from_args(args: argparse.Namespace) -> "RayExecutor | None":
    """``--ray ...`` -> a :class:`~vmatcher_hloc.matching.executors.RayExecutor`; None without ``--ray``."""
    if args.ray is None:
        if args.ray_workers is not None or args.ray_send_images:
            raise ValueError("--ray-workers and --ray-send-images need --ray auto|ADDRESS")
        return None
    from .matching.executors import RayExecutor

    return RayExecutor(address=args.ray, num_workers=args.ray_workers, send_images=args.ray_send_images)


def model_from_args(args: argparse.Namespace, **options: Any):
    from .api import load_model

    return load_model(args.variant, args.weights, args.device, args.precision, args.opt, subpixel=args.subpixel,
                      **options)


def _max_kps(value: str) -> int | None:
    return None if value.lower() == "none" else int(value)


# ---------------------------------------------------------------------------------------------------
# commands


def cmd_match_pair(args: argparse.Namespace) -> int:
    from .viz import draw_matches, write_image

    matcher = model_from_args(args, rotations=args.rotations)
    images = (args.image0, args.image1)
    matcher.match(*images, args.resize_max, args.resize_force)  # warm-up (JIT kernels, allocator)
    result = matcher.match(*images, args.resize_max, args.resize_force)
    turned = f", {args.image1} turned {result['rotation']} deg" if result["rotation"] else ""
    print(f"{len(result['scores'])} matches in {result['time'] * 1000:.0f} ms "
          f"(VMatcher-{matcher.variant}, {matcher.precision}, {matcher.device}, weights: {matcher.weights}{turned})")
    if args.out:
        write_image(args.out, draw_matches(images[0], images[1], result["keypoints0"], result["keypoints1"]))
        print(f"wrote {args.out}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "image0": str(args.image0), "image1": str(args.image1), "variant": matcher.variant,
            "weights": matcher.weights, "precision": matcher.precision, "time_s": result["time"],
            "rotation": result["rotation"],
            "keypoints0": result["keypoints0"].tolist(), "keypoints1": result["keypoints1"].tolist(),
            "scores": result["scores"].tolist()}))
        print(f"wrote {args.json}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import map_synthetic_scene, print_map_report, run_demo

    code = run_demo(model_from_args(args), args.resize_max, args.resize_force, Path(args.out))
    if args.no_map:
        return code
    summary = map_synthetic_scene(Path(args.outputs), args.variant, args.weights, args.precision, args.device)
    print_map_report(summary)
    return code if summary["model"] is not None else 1


def cmd_weights_list(args: argparse.Namespace) -> int:
    from .weights import cache_dir, describe_cache, shipped_weights

    print(f"cache: {cache_dir()}")
    print(f"{'variant':<8} {'name':<14} {'shipped':<8} {'official':<9} cached official file")
    for spec in MODELS.values():
        shipped = shipped_weights(spec.variant)
        print(f"{spec.variant:<8} {spec.name:<14} {'yes' if shipped else 'no':<8} "
              f"{'yes' if spec.official else 'none':<9} {describe_cache(spec)}")
        if shipped:
            print(f"{'':<8} shipped: {shipped}")
    return 0


def cmd_weights_download(args: argparse.Namespace) -> int:
    from .weights import resolve_official, sidecar_path

    path = resolve_official(args.variant, base_url=args.url, force=args.force)
    data = json.loads(sidecar_path(path).read_text())
    print(f"{path}  {data['size']} bytes  sha256 {data['sha256']}")
    return 0


def cmd_weights_info(args: argparse.Namespace) -> int:
    from .weights import inspect_file

    report = inspect_file(args.path, check=not args.no_check)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    for key, value in report.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}={v}" for k, v in value.items())
        elif isinstance(value, list):
            value = ", ".join(map(str, value))
        print(f"{key:<15} {value}")
    return 0


def cmd_match(args: argparse.Namespace) -> int:
    from .matching import get_conf, main

    executor = executor_from_args(args)
    conf = get_conf(args.conf)
    for key in ("variant", "weights", "device", "precision", "rotations"):
        if getattr(args, key) is not None:
            conf["model"][key] = getattr(args, key)
    if args.opt:
        conf["model"]["opt"] = True
    if args.resize_max is not None:
        conf["preprocessing"]["resize_max"] = args.resize_max
    features_ref = [Path(p) for p in args.features_ref] if args.features_ref else None
    feats, matches = main(conf, args.pairs, args.images, args.export, matches=args.matches,
                          features=args.features, features_ref=features_ref, max_kps=args.max_kps,
                          overwrite=args.overwrite, executor=executor)
    print(f"features: {feats}\nmatches: {matches}")
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    from .sfm.mapping import format_summary, map_images

    executor = executor_from_args(args)
    trials = {} if args.mapper_trials is None else {"mapper_trials": args.mapper_trials}
    summary = map_images(args.images, args.outputs, pairs=args.pairs, conf=args.conf, variant=args.variant,
                         weights=args.weights, mapper=args.mapper, camera_mode=args.camera_mode,
                         camera_model=args.camera_model, camera_params=args.camera_params, max_kps=args.max_kps,
                         resize_max=args.resize_max, descriptors=args.descriptors, viz=args.viz,
                         rotations=args.rotations, repair_cameras=not args.no_camera_repair, executor=executor,
                         **trials)
    print(format_summary(summary))
    return 0 if summary["model"] is not None else 1


def cmd_triangulate(args: argparse.Namespace) -> int:
    from .matching import get_conf, main as match_dense
    from .sfm import triangulation
    from .sfm.summary import summarize

    conf = get_conf(args.conf)
    for key in ("variant", "weights"):
        if getattr(args, key) is not None:
            conf["model"][key] = getattr(args, key)
    if args.resize_max is not None:
        conf["preprocessing"]["resize_max"] = args.resize_max
    features, matches = match_dense(conf, args.pairs, args.images, args.outputs, max_kps=args.max_kps)
    rec = triangulation.main(Path(args.outputs) / "sfm", args.reference, args.images, args.pairs, features, matches)
    stats = summarize(rec)
    print(f"triangulated {stats['num_points3D']} points in {stats['num_reg_images']} posed images, mean track "
          f"length {stats['mean_track_length']:.2f}; model: {Path(args.outputs) / 'sfm'}")
    return 0 if stats["num_points3D"] > 0 else 1


def cmd_localize(args: argparse.Namespace) -> int:
    from .localization.localize import format_summary, localize_images

    summary = localize_images(args.model, args.images, args.queries, args.outputs,
                              pairs=args.retrieval or args.pairs, conf=args.conf, variant=args.variant,
                              weights=args.weights, resize_max=args.resize_max, estimator=args.estimator,
                              ransac_thresh=args.ransac_thresh, covisibility_clustering=args.covisibility_clustering,
                              features=args.features, rotations=args.rotations)
    print(format_summary(summary))
    return 0 if summary["localized"] > 0 else 1


def _wrote(pairs: list) -> int:
    print(f"wrote {len(pairs)} pairs")
    return 0


def cmd_pairs(args: argparse.Namespace) -> int:
    from . import pairs as P

    if args.pairs_command == "exhaustive":
        return _wrote(P.pairs_from_exhaustive(args.output, args.image_list, args.features, args.ref_list,
                                              args.ref_features, args.images, args.ref_images))
    if args.pairs_command == "sequential":
        return _wrote(P.pairs_from_sequential(args.output, args.image_list, args.images, args.window,
                                              args.loop_closure, args.retrieval, args.descriptors, args.num_loc))
    if args.pairs_command == "covisibility":
        return _wrote(P.pairs_from_covisibility(args.model, args.output, args.num_matched))
    if args.retrieval is not None:
        return _wrote(P.pairs_from_retrieval_file(args.retrieval, args.output, args.num_matched, args.query_prefix))
    return _wrote(P.pairs_from_retrieval(args.descriptors, args.output, args.num_matched, args.query_prefix,
                                         args.query_list, args.db_prefix, args.db_list, args.db_model,
                                         args.db_descriptors))


def cmd_train(args: argparse.Namespace) -> int:
    from .train import average_weights, export_weights

    if args.action != "run":
        if args.action == "export":
            if len(args.paths) != 2:
                raise ValueError("usage: vmatcher-hloc train export CKPT OUT")
            out = export_weights(args.paths[0], args.paths[1], args.dtype)
        else:
            if len(args.paths) < 3:
                raise ValueError("usage: vmatcher-hloc train average A.pt B.pt [...] OUT.pt")
            out = average_weights(args.paths[:-1], args.paths[-1], args.dtype)
        print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
        return 0
    if args.paths:
        raise ValueError(f"unexpected arguments {args.paths}; did you mean 'train export CKPT OUT'?")
    if args.config is None:
        raise ValueError("train needs --config CONFIG.yaml")
    from .train.trainer import Trainer, load_config, use_photo_folders

    cfg = load_config(args.config, args.set)
    if args.data:
        use_photo_folders(cfg.data, args.data)
    if args.run_dir:
        cfg.run_dir = str(Path(args.run_dir).resolve())
    trainer = Trainer(cfg, args.config)
    if args.resume:
        trainer.resume(args.resume)
    trainer.run()
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from . import evaluation as E

    proto = args.eval_command
    overrides: dict[str, Any] = {}
    if args.thr is not None:
        overrides["thr"] = args.thr
    elif proto == "scannet1500":  # the reference's ScanNet coarse threshold (full / Opt)
        overrides["thr"] = 5.0 if args.opt else 0.05
    if proto == "hpatches" and args.opt:
        overrides["border_rm"] = 0  # the reference's HPatches-Opt setting
    matcher = model_from_args(args, rotations=args.rotations, **overrides)
    search = "-rot" if len(matcher.rotations) > 1 else ""
    label = f"VMatcher-{matcher.variant}{'-Opt' if matcher.opt else ''}{search}"
    matchers: dict[str, Any] = {label: E.VMatcherPairs(matcher)}
    if args.baseline == "sift":
        matchers["SIFT"] = E.SiftPairs()
    common = dict(estimators=args.estimators, threshold=args.ransac_thresh, example=args.example,
                  warmup=args.warmup)
    pose = ({} if proto in ("hpatches", "homography-folder") else
            dict(eval_times=args.eval_times, max_pairs=args.max_pairs, seed=args.seed))
    if proto == "hpatches":
        result = E.evaluate_hpatches(args.data, matchers, k=args.top_k, alteration=args.alteration,
                                     ignore_sequences=() if args.all_sequences else E.IGNORED_SEQUENCES,
                                     max_pairs=args.max_pairs, **common)
    elif proto == "megadepth1500":
        result = E.evaluate_megadepth1500(args.data, matchers, args.scene_info, args.resize, **pose, **common)
    elif proto == "scannet1500":
        result = E.evaluate_scannet1500(args.data, matchers, args.pairs_npz, args.intrinsics, **pose, **common)
    elif proto == "colmap-pairs":
        result = E.evaluate_colmap_pairs(args.model, args.images, matchers, args.pairs, args.min_covisible,
                                         args.resize, **pose, **common)
    else:
        if len(args.size) > 2:
            raise ValueError(f"--size takes H W or one side, got {len(args.size)} numbers")
        size = tuple(args.size) * (2 if len(args.size) == 1 else 1)
        result = E.evaluate_homography_folder(args.images, matchers, args.pairs, size, args.seed, args.max_angle,
                                              args.max_zoom, not args.no_photometric, args.scale, k=args.top_k,
                                              **common)
    result.settings["model"] = repr(matcher)
    paths = E.write_report(result, args.output)
    print(E.format_table(result))
    groups = E.format_group_tables(result, max_values=10)
    if groups:
        print("\n" + groups)
    print(f"\nwrote {', '.join(str(p) for p in paths.values())}")
    return 0


def _add_eval_parser(subparsers: Any) -> None:
    from .evaluation.matchers import BASELINES
    from .evaluation.metrics import HOMOGRAPHY_METHODS

    p = subparsers.add_parser("eval", help="benchmarks: HPatches, MegaDepth-1500, ScanNet-1500, COLMAP pairs, "
                                           "homographies of an image folder")
    sub = p.add_subparsers(dest="eval_command", required=True)
    specs = {
        "hpatches": ("HPatches: corner-error AUC@3/5/10 px (short side 480, top-k matches)", 3.0),
        "megadepth1500": ("MegaDepth-1500: relative pose AUC@5/10/20 deg (long side 1184)", 2.0),
        "scannet1500": ("ScanNet-1500: relative pose AUC@5/10/20 deg (640x480)", 2.0),
        "colmap-pairs": ("relative pose AUC@5/10/20 deg of image pairs against a COLMAP model", 2.0),
        "homography-folder": ("corner-error AUC@3/5/10 px of synthetic homographies over image folders", 3.0),
    }
    for name, (help_text, ransac) in specs.items():
        e = sub.add_parser(name, help=help_text, description=help_text)
        if name in ("hpatches", "megadepth1500", "scannet1500"):
            e.add_argument("--data", type=Path, required=True, help="the benchmark's folder")
        add_model_arguments(e)
        add_rotations_argument(e)
        e.add_argument("--thr", type=float, default=None,
                       help="coarse threshold (default: the protocol's; ScanNet 0.05, or 5 with --opt)")
        e.add_argument("--output", type=Path, required=True,
                       help="folder for results.json, pairs.csv, auc_curves.png, match_example.png, table.md")
        e.add_argument("--baseline", choices=BASELINES, default="sift" if name == "homography-folder" else "none",
                       help="add a baseline column on the same pairs (sift: OpenCV SIFT, ratio 0.8, same RANSAC)")
        e.add_argument("--estimators", nargs="+", choices=HOMOGRAPHY_METHODS, default=list(HOMOGRAPHY_METHODS),
                       help="PoseLib LO-RANSAC and/or OpenCV RANSAC (default both; the paper's is poselib)")
        e.add_argument("--ransac-thresh", type=float, default=ransac, help=f"RANSAC threshold, px (default {ransac:g})")
        e.add_argument("--example", type=int, default=0, help="index of the pair drawn in match_example.png")
        e.add_argument("--warmup", type=int, default=1, help="untimed matcher calls before the first timed one")
        if name in ("hpatches", "homography-folder"):
            e.add_argument("--top-k", type=int, default=1024, help="matches kept by score (default 1024; 0: all)")
        else:
            e.add_argument("--eval-times", type=int, default=5,
                           help="RANSAC runs per pair, each on a fresh permutation of the matches (default 5)")
            e.add_argument("--seed", type=int, default=0, help="seed of the permutations")
        if name != "homography-folder":
            e.add_argument("--max-pairs", type=int, default=None, help="only this many pairs, evenly spaced")
        e.set_defaults(func=cmd_eval)
        if name == "hpatches":
            e.add_argument("--alteration", choices=["all", "i", "v"], default="all",
                           help="all sequences, illumination (i) or viewpoint (v) only")
            e.add_argument("--all-sequences", action="store_true",
                           help="keep the 8 large sequences the literature leaves out")
        elif name == "megadepth1500":
            e.add_argument("--scene-info", type=Path, nargs="+", default=None,
                           help="scene-info .npz files or folders (default: found in --data)")
            e.add_argument("--resize", type=int, default=1184, help="long side (default 1184, the protocol's)")
        elif name == "scannet1500":
            e.add_argument("--pairs-npz", type=Path, default=None, help="test.npz (default: --data/test.npz)")
            e.add_argument("--intrinsics", type=Path, default=None,
                           help="intrinsics.npz (default: --data/intrinsics.npz)")
        elif name == "colmap-pairs":
            e.add_argument("--model", type=Path, required=True, help="COLMAP model folder (the ground truth)")
            e.add_argument("--images", type=Path, required=True, help="image folder (the model's names relative to it)")
            g = e.add_mutually_exclusive_group()
            g.add_argument("--pairs", type=Path, default=None, help="pairs file, 'name0 name1' per line")
            g.add_argument("--min-covisible", type=int, default=50,
                           help="else every pair sharing at least this many 3-D points (default 50)")
            e.add_argument("--resize", type=int, default=1184, help="long side for matching (default 1184)")
        else:
            e.add_argument("--images", nargs="+", required=True,
                           help="image folders or files, or skimage:NAME (scikit-image's photos)")
            e.add_argument("--pairs", type=int, default=100, help="number of pairs (default 100)")
            e.add_argument("--size", type=int, nargs="+", default=[256], metavar="PX",
                           help="view size: H W, or one side for a square (default 256; multiples of 8)")
            e.add_argument("--seed", type=int, default=777, help="seed of the pairs (default 777)")
            e.add_argument("--max-angle", type=float, default=25.0, help="rotation per view, deg (default 25)")
            e.add_argument("--max-zoom", type=float, default=1.25, help="zoom per view within [1/z, z] (default 1.25)")
            e.add_argument("--no-photometric", action="store_true", help="no brightness/contrast/blur/noise changes")
            e.add_argument("--scale", type=float, default=1.0,
                           help="enlarge both views by this before matching (both methods; errors in view pixels)")


# ---------------------------------------------------------------------------------------------------
# the parser


def _add_names_arguments(p: argparse.ArgumentParser, ref: bool = False) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--images", type=Path, help="image folder (all images below it, sorted)")
    g.add_argument("--image-list", type=Path, help="text file with one image name per line")
    g.add_argument("--features", type=Path, help="hloc features file (its image names)")
    if ref:
        r = p.add_mutually_exclusive_group()
        r.add_argument("--ref-images", type=Path)
        r.add_argument("--ref-list", type=Path)
        r.add_argument("--ref-features", type=Path)


def _add_pairs_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("pairs", help="write image pairs (hloc pairs format)")
    p.set_defaults(func=cmd_pairs)
    sub = p.add_subparsers(dest="pairs_command", required=True)
    e = sub.add_parser("exhaustive", help="all pairs, or queries x references")
    e.add_argument("--output", type=Path, required=True)
    _add_names_arguments(e, ref=True)
    s = sub.add_parser("sequential", help="each image with the next N (video order)")
    s.add_argument("--output", type=Path, required=True)
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--images", type=Path)
    g.add_argument("--image-list", type=Path)
    s.add_argument("--window", type=int, default=5)
    s.add_argument("--loop-closure", action="store_true", help="the sequence is a loop: wrap around the ends")
    s.add_argument("--descriptors", type=Path, help="global descriptors for retrieval loop closure")
    s.add_argument("--retrieval", type=Path, help="ranked retrieval pairs for loop closure")
    s.add_argument("--num-loc", type=int, default=5, help="retrieved loop-closure images per image")
    c = sub.add_parser("covisibility", help="top-k covisible images in a COLMAP model")
    c.add_argument("--model", type=Path, required=True)
    c.add_argument("--output", type=Path, required=True)
    c.add_argument("--num-matched", type=int, required=True)
    r = sub.add_parser("retrieval", help="top-k by global descriptors, or top-k of a retrieval pairs file")
    r.add_argument("--output", type=Path, required=True)
    r.add_argument("--num-matched", type=int, required=True)
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument("--descriptors", type=Path, help="hloc global-descriptor file")
    src.add_argument("--retrieval", type=Path, help="ranked pairs file (e.g. pairs-query-netvlad50.txt)")
    r.add_argument("--query-prefix", nargs="+")
    r.add_argument("--query-list", type=Path)
    r.add_argument("--db-prefix", nargs="+")
    r.add_argument("--db-list", type=Path)
    r.add_argument("--db-model", type=Path)
    r.add_argument("--db-descriptors", type=Path)


def _add_match_parser(subparsers: Any) -> None:
    from .matching.confs import CONF_NAMES, confs

    p = subparsers.add_parser("match", help="dense matching of image pairs to hloc features/matches HDF5 files")
    p.add_argument("--images", type=Path, required=True, help="image root (names in the pairs are relative to it)")
    p.add_argument("--pairs", type=Path, required=True, help="pairs file ('name0 name1' per line)")
    p.add_argument("--export", type=Path, required=True, help="output folder")
    p.add_argument("--conf", default="vmatcher", choices=list(confs), metavar="CONF",
                   help=f"dense conf: {', '.join(CONF_NAMES)} (default vmatcher)")
    p.add_argument("--variant", type=_variant, default=None, help="model variant (default: the conf's)")
    p.add_argument("--weights", default=None,
                   help="official, shipped, random or a checkpoint path (default: the conf's, official)")
    p.add_argument("--opt", action="store_true", help="Opt coarse matching")
    p.add_argument("--features-ref", type=Path, nargs="+", help="reference features (keypoints kept fixed)")
    p.add_argument("--max-kps", type=_max_kps, default=8192, help="keypoints kept per image, or 'none'")
    p.add_argument("--overwrite", action="store_true", help="recompute every pair")
    p.add_argument("--matches", type=Path, default=None, help="matches file (default: <output>_<pairs stem>.h5)")
    p.add_argument("--features", type=Path, default=None, help="features file (needs --matches)")
    p.add_argument("--device", default=None)
    p.add_argument("--precision", default=None, choices=PRECISIONS)
    p.add_argument("--resize-max", type=int, default=None)
    add_rotations_argument(p)
    add_ray_arguments(p)
    p.set_defaults(func=cmd_match)


def _add_map_parsers(subparsers: Any) -> None:
    from .matching.confs import CONF_NAMES, confs

    for name in ("map", "triangulate"):
        if name == "map":
            p = subparsers.add_parser("map", help="an image folder -> a COLMAP model (pairs, matching, SfM)")
            p.add_argument("--pairs", default=None,
                           help="exhaustive (default below 50 images), sequential:N, retrieval:K, or a pairs file")
            p.add_argument("--descriptors", type=Path, default=None,
                           help="hloc global-descriptor file for retrieval:K (default: computed from the network)")
            p.add_argument("--mapper", default="incremental", choices=["incremental", "global", "hierarchical"])
            p.add_argument("--mapper-trials", type=int, default=None, metavar="N",
                           help="incremental mapper: rerun with other seeds (at most N runs in all) while the "
                                "largest model misses images or has suspect ones (diverged cameras); 1 = one run, "
                                "as hloc (default: sfm.reconstruction.DEFAULT_MAPPER_TRIALS, 4)")
            p.add_argument("--no-camera-repair", action="store_true",
                           help="keep cameras whose bundle adjustment diverged as COLMAP left them, as hloc "
                                "(default: register their images again from the prior camera)")
            p.add_argument("--camera-mode", default="auto", choices=["auto", "single", "per_image", "per_folder"])
            p.add_argument("--camera-model", default=None, help="COLMAP camera model, e.g. SIMPLE_RADIAL, PINHOLE")
            p.add_argument("--camera-params", default=None, help="its parameters, e.g. '500,320,240'")
            p.add_argument("--viz", action="store_true", help="write a picture and an HTML view of the model")
            add_rotations_argument(p)
            add_ray_arguments(p)
            p.set_defaults(func=cmd_map)
        else:
            p = subparsers.add_parser("triangulate", help="3-D points for the known poses of a COLMAP model")
            p.add_argument("--reference", type=Path, required=True, help="COLMAP model with the known poses")
            p.add_argument("--pairs", type=Path, required=True, help="pairs file")
            p.set_defaults(func=cmd_triangulate)
        p.add_argument("--images", type=Path, required=True, help="image folder")
        p.add_argument("--outputs", type=Path, required=True, help="output folder (HDF5 files and sfm/)")
        p.add_argument("--conf", default="vmatcher_mapping", choices=list(confs), metavar="CONF",
                       help=f"dense conf: {', '.join(CONF_NAMES)} (default vmatcher_mapping)")
        p.add_argument("--variant", type=_variant, default=None, help="model variant (default: the conf's, B)")
        p.add_argument("--weights", default=None, help="official (default), shipped, random or a checkpoint path")
        p.add_argument("--resize-max", type=int, default=None, help="long side for matching (default: the conf's)")
        p.add_argument("--max-kps", type=_max_kps, default=8192, help="keypoints kept per image, or 'none'")


def _add_localize_parser(subparsers: Any) -> None:
    from .localization.estimators import ESTIMATORS

    p = subparsers.add_parser("localize", help="camera poses of new photos in a model made by 'map'")
    p.add_argument("--model", type=Path, required=True, help="the map's model folder (<map outputs>/sfm)")
    p.add_argument("--images", type=Path, required=True, help="the map's image folder")
    p.add_argument("--queries", type=Path, required=True,
                   help="a folder of photos (intrinsics from EXIF, else estimated), or a query list "
                        "'name MODEL W H params...' with names relative to --images")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--retrieval", type=Path, default=None, help="retrieval pairs file 'query db' per line")
    g.add_argument("--pairs", default=None,
                   help="exhaustive (every map image) or retrieval:K (built-in global descriptors; default "
                        "retrieval:10, i.e. exhaustive for maps of up to 10 images)")
    p.add_argument("--outputs", type=Path, required=True, help="output folder (matches, results.txt, summary.json)")
    p.add_argument("--conf", default=None, metavar="CONF",
                   help="dense conf name or JSON file (default: the map's conf, from its summary.json)")
    p.add_argument("--variant", type=_variant, default=None, help="model variant (default: the conf's)")
    p.add_argument("--weights", default=None, help="official, shipped, random or a checkpoint path")
    p.add_argument("--resize-max", type=int, default=None, help="long side for matching (default: the conf's)")
    p.add_argument("--estimator", default="pycolmap", choices=list(ESTIMATORS), help="absolute-pose solver")
    p.add_argument("--ransac-thresh", type=float, default=12.0, help="PnP RANSAC threshold in pixels (default 12)")
    p.add_argument("--covisibility-clustering", action="store_true",
                   help="localize against each covisible cluster of the retrieved images, keep the best")
    p.add_argument("--features", type=Path, default=None,
                   help="the map's features file (default: from the map's summary.json)")
    add_rotations_argument(p)
    p.set_defaults(func=cmd_localize)


def _add_weights_parser(subparsers: Any) -> None:
    from .registry import official_variants

    parser = subparsers.add_parser("weights", help="list, download and inspect VMatcher weights")
    actions = parser.add_subparsers(dest="action", required=True)
    p = actions.add_parser("list", help="variants, shipped/official weights and the cache")
    p.set_defaults(func=cmd_weights_list)
    p = actions.add_parser("download", help="download an official checkpoint into the cache")
    p.add_argument("variant", type=_variant, help=f"one of {', '.join(official_variants())}")
    p.add_argument("--force", action="store_true", help="download again even when cached")
    p.add_argument("--url", default=None, help="Google Drive base URL (default $VMATCHER_HLOC_GDRIVE_URL or Drive)")
    p.set_defaults(func=cmd_weights_download)
    p = actions.add_parser("info", help="entries, variant, dtypes and parameter count of a weights file")
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--no-check", action="store_true", help="skip the strict load into the model")
    p.set_defaults(func=cmd_weights_info)


def _add_train_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("train", help="train VMatcher, or export trained weights",
                              description="Train VMatcher from a YAML config (resumable), or export a "
                                          "training checkpoint as shippable fp16 weights:\n"
                                          "  vmatcher-hloc train --config CONFIG [--data PHOTOS] [--resume CKPT]\n"
                                          "  vmatcher-hloc train export CKPT OUT.pt\n"
                                          "  vmatcher-hloc train average A.pt B.pt [...] OUT.pt",
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", nargs="?", choices=["run", "export", "average"], default="run")
    p.add_argument("paths", nargs="*", help="export: CKPT OUT; average: the weights files, then OUT")
    p.add_argument("--config", help="training YAML config (configs/train_*.yaml)")
    p.add_argument("--data", action="append", default=[], metavar="DIR",
                   help="photo folder for the homography pairs, in place of the folders in the config's "
                        "data.sources (its skimage: entries stay); repeatable")
    p.add_argument("--run-dir", help="where checkpoints and logs go (default: the config's run_dir)")
    p.add_argument("--resume", help="continue from this checkpoint (weights, optimizer, counters)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config entry, e.g. optim.total_steps=40000 (repeatable)")
    p.add_argument("--dtype", default="float16", choices=["float16", "float32"], help="export precision")
    p.set_defaults(func=cmd_train)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vmatcher-hloc", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging, tracebacks on errors")
    subparsers = parser.add_subparsers(dest="command", required=True)

    p = subparsers.add_parser("demo", help="match the Middlebury stereo pair and score it against ground truth")
    add_model_arguments(p, variant="T", weights="shipped")
    add_resize_arguments(p)
    p.add_argument("--out", default="demo_matches.png", help="match picture to write")
    p.add_argument("--outputs", default="demo_outputs", help="folder for the synthetic scene and its model")
    p.add_argument("--no-map", action="store_true", help="only the stereo pair, no mapping")
    p.set_defaults(func=cmd_demo)

    p = subparsers.add_parser("match-pair", help="match two images, draw and/or export the matches")
    p.add_argument("image0", type=Path)
    p.add_argument("image1", type=Path)
    add_model_arguments(p)
    add_resize_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="match picture (PNG/JPG)")
    p.add_argument("--json", type=Path, default=None, help="write keypoints and scores as JSON")
    add_rotations_argument(p)
    p.set_defaults(func=cmd_match_pair)

    _add_match_parser(subparsers)
    _add_map_parsers(subparsers)
    _add_localize_parser(subparsers)
    _add_pairs_parser(subparsers)
    _add_weights_parser(subparsers)
    _add_train_parser(subparsers)
    _add_eval_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="[%(asctime)s %(name)s %(levelname)s] %(message)s", datefmt="%H:%M:%S")
    try:
        return int(args.func(args) or 0)
    except (VMatcherError, FileNotFoundError, ValueError) as err:
        if args.verbose:
            raise
        print(f"vmatcher-hloc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

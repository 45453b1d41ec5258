"""hloc-compatible dense matching: pairs -> keypoint-merged features and matches HDF5 files (spec §2-§8).

``main(conf, pairs, image_dir, export_dir, ...)`` has hloc's ``match_dense.main`` signature, output naming and
return value; ``confs`` holds the VMatcher confs. CLI: ``vmatcher-hloc match --images DIR --pairs FILE --export DIR``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .confs import confs, get_conf, make_conf
from .core import match_and_assign, match_dense, main
from .dense import VMatcherDense, preprocess, register_matcher
from .h5io import find_pair, get_keypoints, get_matches, list_h5_names, names_to_pair, names_to_pair_old
from .merge import kpids_to_matches0, to_cpts

__all__ = ["main", "match_and_assign", "match_dense", "confs", "get_conf", "make_conf", "VMatcherDense",
           "register_matcher", "preprocess", "names_to_pair", "names_to_pair_old", "find_pair", "get_keypoints",
           "get_matches", "list_h5_names", "kpids_to_matches0", "to_cpts", "add_subcommands"]


def _max_kps(value: str):
    return None if value.lower() == "none" else int(value)


def _cmd_match(args: argparse.Namespace) -> int:
    conf = get_conf(args.conf)
    if args.weights is not None:
        conf["model"]["checkpoint"] = args.weights
    if args.device is not None:
        conf["model"]["device"] = args.device
    if args.precision is not None:
        conf["model"]["precision"] = args.precision
    if args.resize_max is not None:
        conf["preprocessing"]["resize_max"] = args.resize_max
    features_ref = [Path(p) for p in args.features_ref] if args.features_ref else None
    feats, matches = main(conf, args.pairs, args.images, args.export, matches=args.matches,
                          features=args.features, features_ref=features_ref, max_kps=args.max_kps,
                          overwrite=args.overwrite)
    print(f"features: {feats}\nmatches: {matches}")
    return 0


def add_subcommands(subparsers) -> None:
    p = subparsers.add_parser("match", help="dense matching of image pairs to hloc features/matches HDF5 files")
    p.add_argument("--images", type=Path, required=True, help="image root (names in the pairs are relative to it)")
    p.add_argument("--pairs", type=Path, required=True, help="pairs file ('name0 name1' per line)")
    p.add_argument("--export", type=Path, required=True, help="output folder")
    p.add_argument("--conf", default="vmatcher_aachen", choices=list(confs))
    p.add_argument("--features-ref", type=Path, nargs="+", help="reference features (keypoints kept fixed)")
    p.add_argument("--max-kps", type=_max_kps, default=8192, help="keypoints kept per image, or 'none'")
    p.add_argument("--overwrite", action="store_true", help="recompute every pair")
    p.add_argument("--matches", type=Path, default=None, help="matches file (default: <output>_<pairs stem>.h5)")
    p.add_argument("--features", type=Path, default=None, help="features file (needs --matches)")
    p.add_argument("--weights", default=None, help="checkpoint path or 'official' (default: shipped weights)")
    p.add_argument("--device", default=None)
    p.add_argument("--precision", default=None, choices=["auto", "fp32", "bf16", "fp16"])
    p.add_argument("--resize-max", type=int, default=None)
    p.set_defaults(func=_cmd_match)

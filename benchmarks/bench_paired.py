"""Held-out homography AUC of two VMatcher-T weights files on the same pairs, with a paired bootstrap of the
difference: tells a change between two files from the sampling noise of the pairs.

The pairs are those of ``bench_homography.py`` (the training config's held-out photos and homography ranges,
256 px, OpenCV RANSAC 3 px), for each ``--seeds`` value, ``--pairs`` per seed.

    python benchmarks/bench_paired.py --data ../shared/data --weights shipped OTHER.pt [--seeds 777 2027]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_homography import held_out_split  # noqa: E402
from bench_matchers import WEIGHTS_HELP, load_vmatcher  # noqa: E402
from vmatcher_hloc.evaluation import VMatcherPairs, evaluate_homography_folder  # noqa: E402
from vmatcher_hloc.evaluation.metrics import pose_auc  # noqa: E402

THRESHOLDS = (3, 5, 10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", nargs=2, required=True, metavar=("FIRST", "SECOND"), help=WEIGHTS_HELP)
    parser.add_argument("--data", type=Path, nargs="+", default=None, help="photo folder(s) (default: data/)")
    parser.add_argument("--config", default="configs/train_homography_t.yaml", help="for the held-out split")
    parser.add_argument("--pairs", type=int, default=100, help="pairs per seed")
    parser.add_argument("--seeds", type=int, nargs="+", default=[777, 2027])
    parser.add_argument("--bootstrap", type=int, default=2000, help="resamples of the pairs")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    val, h = held_out_split(args.config, args.data)
    names = ("first", "second")
    matchers = {n: VMatcherPairs(load_vmatcher("T", w, device="cpu", precision="fp32"))
                for n, w in zip(names, args.weights)}
    errors: dict[str, list[float]] = {n: [] for n in names}
    for seed in args.seeds:
        result = evaluate_homography_folder(val, matchers, args.pairs, (256, 256), seed, h["max_angle"],
                                            h["scale_range"][1], estimators=("opencv",), example=None)
        for n in names:
            errors[n] += list(result.errors[n]["opencv"])
    first, second = (np.asarray(errors[n]) for n in names)
    aucs = lambda e: np.asarray(pose_auc(list(e), THRESHOLDS))  # noqa: E731
    auc = {"first": aucs(first), "second": aucs(second)}
    rng = np.random.default_rng(0)
    diffs = []
    for _ in range(args.bootstrap):
        i = rng.integers(0, len(first), len(first))
        diffs.append(aucs(second[i]) - aucs(first[i]))
    low, high = np.percentile(diffs, [2.5, 97.5], axis=0)
    print(f"{len(first)} held-out pairs (seeds {', '.join(map(str, args.seeds))}), OpenCV RANSAC 3 px")
    for n, w in zip(names, args.weights):
        print(f"  {n:6s} {w}: AUC@3/5/10 " + " / ".join(f"{a:.3f}" for a in auc[n]))
    for t, d, lo, hi in zip(THRESHOLDS, auc["second"] - auc["first"], low, high):
        print(f"  AUC@{t}: second - first {d:+.3f}, 95 % paired bootstrap [{lo:+.3f}, {hi:+.3f}]")


if __name__ == "__main__":
    main()

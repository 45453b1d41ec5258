"""Keypoint aggregation speed: vectorised merging vs a plain transcription of hloc's merging.

Synthetic SfM-like scene: images in a sequence, each paired with its next neighbours, ``--matches`` raw dense
matches per pair on ~1200 px images (refined side sub-pixel and clustered, lattice side on half-integers), scores
in (0, 1). Both implementations run the whole merging stage of ``match_and_assign`` in memory (aggregation,
``max_kps`` truncation, re-assignment) and must produce identical keypoints and matches0.

    MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=17179869184 \\
        python benchmarks/bench_merge.py --pairs 500 --matches 3000 --repeat 3
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.hloc_merge_reference import ref_merge  # noqa: E402
from vmatcher_hloc.matching import merge  # noqa: E402

# The plain reference (a transcription of hloc's merging) is in benchmarks/hloc_merge_reference.py.


def vectorised_merge(conf, pairs, raw, required, max_kps=None):
    """``merge.aggregate`` in hloc's pair order, then (``max_kps``) re-assignment to the final keypoints."""
    order = merge.sort_pairs(list(pairs))
    features, matches = merge.aggregate(order, lambda a, b: raw[(a, b)], set(required), {}, conf["max_error"],
                                        conf["cell_size"], max_kps)
    if max_kps is not None:
        refs = {name: merge.FixedKeypoints(kps) for name, (kps, _) in features.items()}
        matches = {p: merge.assign_matches(*raw[p], refs[p[0]], refs[p[1]], conf["max_error"]) for p in order}
    return features, matches


# ---------------------------------------------------------------------------------------------------------------


def scene(n_pairs: int, n_matches: int, window: int = 5, size: tuple[int, int] = (1184, 888),
          seed: int = 0) -> tuple[list[tuple[str, str]], dict[tuple[str, str], tuple[np.ndarray, ...]]]:
    rng = np.random.default_rng(seed)
    n_images = max(n_pairs // window + window + 1, 2)
    pairs = [(f"db/{i:05d}.jpg", f"db/{j:05d}.jpg") for i in range(n_images) for j in range(i + 1, i + window + 1)
             if j < n_images][:n_pairs]
    raw = {}
    for p in pairs:
        centres = rng.uniform(0, size, (n_matches // 4, 2))
        k0 = centres[rng.integers(0, len(centres), n_matches)] + rng.normal(0, 2.0, (n_matches, 2))
        k1 = np.floor(rng.uniform(0, size, (n_matches, 2))) + 0.5
        raw[p] = (k0.astype(np.float32), k1.astype(np.float32), rng.uniform(0.1, 1, n_matches).astype(np.float32))
    return pairs, raw


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=500)
    parser.add_argument("--matches", type=int, default=3000)
    parser.add_argument("--max-kps", type=int, default=8192)
    parser.add_argument("--max-error", type=float, default=2.0)
    parser.add_argument("--cell-size", type=float, default=8.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    conf = {"max_error": int(args.max_error) if args.max_error.is_integer() else args.max_error,
            "cell_size": int(args.cell_size) if args.cell_size.is_integer() else args.cell_size}
    pairs, raw = scene(args.pairs, args.matches)
    required = {n for p in pairs for n in p}
    print(f"{len(pairs)} pairs x {args.matches} matches, {len(required)} images, conf {conf}, max_kps {args.max_kps}")
    times = {"reference": [], "vectorised": []}
    for _ in range(args.repeat):
        t = time.perf_counter()
        ref = ref_merge(conf, pairs, raw, required, max_kps=args.max_kps)
        times["reference"].append(time.perf_counter() - t)
        t = time.perf_counter()
        ours = vectorised_merge(conf, pairs, raw, required, max_kps=args.max_kps)
        times["vectorised"].append(time.perf_counter() - t)
    same = all(np.array_equal(ours[0][n][0], ref[0][n][0]) and np.array_equal(ours[0][n][1], ref[0][n][1])
               for n in ref[0]) and all(np.array_equal(ours[1][p][0], ref[1][p][0]) for p in ref[1])
    for name, ts in times.items():
        runs = ", ".join(f"{x:.3f}" for x in ts)
        print(f"{name:>10}: median {statistics.median(ts):.3f} s, min {min(ts):.3f} s  ({runs})")
    speedup = statistics.median(times["reference"]) / statistics.median(times["vectorised"])
    best = min(times["reference"]) / min(times["vectorised"])
    n_kps = sum(len(k) for k, _ in ours[0].values())
    print(f"speed-up: {speedup:.1f}x (median), {best:.1f}x (min); identical output: {same}; {n_kps} keypoints")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()

"""Recall of retrieval pairs (``vmatcher_hloc.retrieval``) against exhaustive-pair ground truth.

Ground truth: a pair overlaps when at least ``--min-inliers`` (20) SIFT matches survive verification (OpenCV
SIFT, 2000 features at long side <= 1024, mutual nearest neighbours with Lowe's ratio 0.8, MAGSAC fundamental
matrix at 1 px). Computed for every pair within a scene, and for 100 random cross-scene pairs plus the
cross-landmark phototourism pairs, which never overlap: their maximum (13) is printed as the noise floor the
threshold must clear (a plain 2 px RANSAC without the mutual check let such pairs reach 109). Phototourism
pairs of different landmarks never count as overlapping.

Each scene is evaluated alone, then all images together ("mixed"): recall@K = |GT pairs among the symmetric
top-K pairs of ``pairs_from_global``| / |GT pairs|; "scenes" pools the per-scene GT pairs. The mixed set also
reports the fraction of retrieved pairs whose two images show the same scene ("prec").

Poolings: the built-in ones of :mod:`vmatcher_hloc.retrieval` (backbone features, and with ``--stack`` the
features after the layer stack, x mean, GeM, power-normalised mean, max), a VLAD-lite and a centred GeM (both
fitted on the evaluated images themselves; not shipped) and random descriptors (mean over seeds). The shipped
default also runs end to end through ``compute_global_descriptors`` and must equal the cached-feature run.

    python tools/retrieval_recall.py            # ~3 min on 2 CPU threads, +1 min of SIFT on the first run
    python tools/retrieval_recall.py --stack    # + the stack poolings: +3.5 min (2.1 s per image)
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import cv2  # noqa: E402
import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vmatcher_hloc.api import load_model  # noqa: E402
from vmatcher_hloc.images import load_and_preprocess  # noqa: E402
from vmatcher_hloc.retrieval import (DEFAULT_POOLING, compute_global_descriptors, local_features,  # noqa: E402
                                     pairs_from_global, pool_features)

DATA = Path(__file__).resolve().parents[1] / "data"  # --root overrides


def scenes(root: Path) -> dict[str, list[str]]:
    """Scene -> image names relative to ``root`` (phototourism is one scene; its landmarks rarely co-occur)."""
    def rel(paths):
        return [p.relative_to(root).as_posix() for p in sorted(paths)]
    holo = sorted((root / "depth_posed/hololens_office_dvmvs/images").glob("*.png"))
    kitchen = sorted((root / "depth_posed/7scenes_redkitchen_tsdf/frames").glob("*.color.jpg"))
    return {
        "sacre_coeur": rel((root / "sacre_coeur/mapping").glob("*.jpg")),
        "sceaux_castle": rel((root / "sceaux_castle").glob("*.jpg")),
        "phototourism": rel((root / "phototourism").glob("*.jpg")),
        "hololens_office": rel(holo[::4]),
        "7scenes_kitchen": rel(kitchen[::7]),
    }


def label(name: str) -> str:
    """The scene an image shows: its folder, or its landmark for phototourism (``<landmark>_<id>_<id>.jpg``)."""
    folder, _, base = name.rpartition("/")
    return "phototourism/" + base.rsplit("_", 2)[0] if folder == "phototourism" else folder


# ---------------------------------------------------------------------------------------------------------------
# ground truth

def sift(path: Path, long_side: int = 1024, n_features: int = 2000):
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    s = long_side / max(image.shape)
    if s < 1:
        image = cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    kp, desc = cv2.SIFT_create(nfeatures=n_features).detectAndCompute(image, None)
    desc = np.zeros((0, 128), np.float32) if desc is None else desc
    return np.float32([k.pt for k in kp]).reshape(-1, 2), torch.from_numpy(desc)


def inliers(f0, f1, ratio: float = 0.8, threshold: float = 1.0) -> int:
    """Mutual nearest neighbours passing Lowe's ratio test, then the inliers of a MAGSAC fundamental matrix."""
    (k0, d0), (k1, d1) = f0, f1
    if len(d0) < 8 or len(d1) < 8:
        return 0
    dist = torch.cdist(d0, d1)  # (N0, N1) L2
    best, idx = dist.topk(2, dim=1, largest=False)
    back = dist.argmin(0)
    i = torch.arange(len(d0))
    keep = (best[:, 0] < ratio * best[:, 1]) & (back[idx[:, 0]] == i)
    i, j = i[keep].numpy(), idx[keep, 0].numpy()
    if len(i) < 8:
        return 0
    _, mask = cv2.findFundamentalMat(k0[i], k1[j], cv2.USAC_MAGSAC, threshold, 0.999, 2000)
    return 0 if mask is None else int(mask.sum())


def ground_truth(root: Path, groups: dict[str, list[str]], cache: Path, n_negatives: int = 100):
    """``"a|b"`` (a < b) -> number of verified SIFT matches, for every same-scene pair and for ``n_negatives``
    random cross-scene pairs (the noise floor: those never overlap); cached in ``cache``."""
    counts = json.loads(cache.read_text()) if cache.exists() else {}
    rng = np.random.default_rng(0)
    scene_names = list(groups)
    negatives = set()
    while len(negatives) < n_negatives:
        s0, s1 = rng.choice(len(scene_names), 2, replace=False)
        a, b = rng.choice(groups[scene_names[s0]]), rng.choice(groups[scene_names[s1]])
        negatives.add(tuple(sorted((str(a), str(b)))))
    todo = [(a, b) for names in groups.values() for a, b in itertools.combinations(sorted(names), 2)]
    todo = [p for p in todo + sorted(negatives) if f"{p[0]}|{p[1]}" not in counts]
    if todo:
        start = time.perf_counter()
        feats = {n: sift(root / n) for n in sorted({n for pair in todo for n in pair})}
        for a, b in todo:
            counts[f"{a}|{b}"] = inliers(feats[a], feats[b])
        cache.write_text(json.dumps(counts))
        print(f"SIFT ground truth: {len(todo)} pairs in {time.perf_counter() - start:.0f} s", flush=True)
    return counts, negatives


# ---------------------------------------------------------------------------------------------------------------
# descriptors

def vlad(tokens_by_name: dict[str, torch.Tensor], k: int = 16, seed: int = 0) -> dict[str, np.ndarray]:
    """VLAD-lite: k-means (on the evaluated images' own L2-normalised local features), intra-normalised
    residual sums, signed square root, L2."""
    feats = {n: torch.nn.functional.normalize(t, dim=-1).numpy() for n, t in tokens_by_name.items()}
    sample = np.concatenate([f[np.random.default_rng(seed).permutation(len(f))[:500]] for f in feats.values()])
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    cv2.setRNGSeed(seed)
    _, _, centers = cv2.kmeans(sample.astype(np.float32), k, None, criteria, 3, cv2.KMEANS_PP_CENTERS)
    out = {}
    for name, f in feats.items():
        assign = np.argmax(f @ centers.T, 1)
        v = np.zeros_like(centers)
        for c in range(k):
            if (assign == c).any():
                v[c] = (f[assign == c] - centers[c]).sum(0)
        v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-12
        v = np.sign(v) * np.sqrt(np.abs(v))
        v = v.ravel()
        out[name] = (v / (np.linalg.norm(v) + 1e-12)).astype(np.float32)
    return out


def write_h5(path: Path, descs: dict[str, np.ndarray]) -> Path:
    with h5py.File(str(path), "w") as fd:
        for name, d in descs.items():
            fd.create_group(name).create_dataset("global_descriptor", data=d)
    return path


def evaluate(desc_file: Path, names: list[str], gt: set, k: int, scene_of: dict[str, str], tmp: Path):
    pairs = pairs_from_global(desc_file, tmp / "pairs.txt", k, names=names)
    found = {tuple(sorted(p)) for p in pairs}
    hits = len(found & gt)
    same = sum(scene_of[a] == scene_of[b] for a, b in found)
    return hits, len(found), same


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, default=DATA)
    parser.add_argument("--resize-max", type=int, default=512)
    parser.add_argument("--min-inliers", type=int, default=20)
    parser.add_argument("--ks", type=int, nargs="+", default=[5, 10])
    parser.add_argument("--stack", action="store_true", help="also the (6x costlier) stack features")
    parser.add_argument("--random-seeds", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "vmatcher_retrieval_cache")
    parser.add_argument("--json", type=Path, help="write the results table here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    args.cache.mkdir(parents=True, exist_ok=True)

    groups = scenes(args.root)
    scene_of = {n: label(n) for names in groups.values() for n in names}
    all_names = [n for names in groups.values() for n in names]
    counts, negatives = ground_truth(args.root, groups, args.cache / "sift_gt_v2.json")
    floor = [counts[f"{a}|{b}"] for a, b in negatives] + [
        c for key, c in counts.items() if all(n.startswith("phototourism/") for n in key.split("|"))
        and label(key.split("|")[0]) != label(key.split("|")[1])]
    print(f"noise floor: verified matches of {len(floor)} never-overlapping pairs (cross-scene, cross-landmark):"
          f" max {max(floor)}, 99th percentile {np.percentile(floor, 99):.0f}; GT threshold {args.min_inliers}")
    group_of = {n: s for s, names in groups.items() for n in names}
    gt = {(a, b) for a, b in (key.split("|") for key, c in counts.items() if c >= args.min_inliers)
          if a in group_of and b in group_of and group_of[a] == group_of[b] and scene_of[a] == scene_of[b]}
    for s, names in groups.items():
        n_gt = sum(group_of[a] == s for a, _ in gt)
        print(f"{s}: {len(names)} images, {n_gt}/{len(names) * (len(names) - 1) // 2} GT overlapping pairs")

    matcher = load_model("T", weights="shipped", device="cpu")
    stages = ["backbone"] + (["stack"] if args.stack else [])
    tokens: dict[str, dict[str, torch.Tensor]] = {s: {} for s in stages}
    seconds = {s: 0.0 for s in stages}
    for name in all_names:
        tensor = load_and_preprocess(args.root / name, args.resize_max, name=name).tensor
        for stage in stages:
            start = time.perf_counter()
            tokens[stage][name] = local_features(matcher, tensor, stage)
            seconds[stage] += time.perf_counter() - start
    for stage in stages:
        print(f"{stage} features: {seconds[stage] / len(all_names):.2f} s per image", flush=True)

    methods: dict[str, list[dict[str, np.ndarray]]] = {}
    rng = np.random.default_rng(0)
    methods["random"] = [{n: np.abs(rng.standard_normal(256)).astype(np.float32) for n in all_names}
                         for _ in range(args.random_seeds)]
    for stage in stages:
        for pool in ("mean", "gem", "mean-pow", "mac"):
            methods[f"{stage}-{pool}"] = [{n: pool_features(t, pool) for n, t in tokens[stage].items()}]
    methods["backbone-vlad16 (fit on the set)"] = [vlad(tokens["backbone"])]
    gem = methods["backbone-gem"][0]
    mean = np.mean(list(gem.values()), 0)
    methods["backbone-gem centred (on the set)"] = [{n: (d - mean) / np.linalg.norm(d - mean) for n, d in gem.items()}]

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # the shipped path end to end
        shipped = compute_global_descriptors(matcher, args.root, all_names, tmp / "shipped.h5",
                                             resize_max=args.resize_max, progress=False)
        with h5py.File(str(shipped), "r") as fd:
            end_to_end = {n: fd[n]["global_descriptor"][()] for n in all_names}
        ref = methods[DEFAULT_POOLING][0]
        worst = max(float(np.abs(end_to_end[n] - ref[n]).max()) for n in all_names)
        print(f"compute_global_descriptors == cached {DEFAULT_POOLING}: max abs diff {worst:.2e}")
        assert worst < 1e-5, worst

        sets = dict(groups)
        sets["mixed"] = all_names
        results = {}
        for method, runs in methods.items():
            row = {}
            for k in args.ks:
                tot = {}
                for set_name, names in sets.items():
                    members = set(names)
                    set_gt = {p for p in gt if p[0] in members and p[1] in members}
                    acc = np.zeros(3)
                    for i, descs in enumerate(runs):
                        f = write_h5(tmp / f"d{i}.h5", descs)
                        acc += evaluate(f, names, set_gt, k, scene_of, tmp)
                    hits, n_found, same = acc / len(runs)
                    tot[set_name] = (hits, len(set_gt), n_found, same)
                scenes_hits = sum(tot[s][0] for s in groups)
                scenes_gt = sum(tot[s][1] for s in groups)
                row[k] = {"per_scene": {s: tot[s][0] / max(tot[s][1], 1) for s in groups},
                          "scenes": scenes_hits / scenes_gt,
                          "mixed": tot["mixed"][0] / tot["mixed"][1],
                          "mixed_same_scene_precision": tot["mixed"][3] / max(tot["mixed"][2], 1),
                          "mixed_pairs": tot["mixed"][2]}
            results[method] = row

    ks = args.ks
    head = f"{'pooling':34s}" + "".join(f" scenes@{k:<3d}" for k in ks) + "".join(f" mixed@{k:<4d}" for k in ks) \
        + "".join(f" prec@{k:<5d}" for k in ks) + "  per-scene@" + str(ks[0]) + " (" + ", ".join(groups) + ")"
    print(f"\nrecall@K, T shipped weights, resize_max {args.resize_max}, GT >= {args.min_inliers} F-inliers")
    print(head)
    for method, row in results.items():
        line = f"{method:34s}" + "".join(f" {row[k]['scenes']:10.3f}" for k in ks) \
            + "".join(f" {row[k]['mixed']:10.3f}" for k in ks) \
            + "".join(f" {row[k]['mixed_same_scene_precision']:10.3f}" for k in ks) \
            + "  " + " ".join(f"{v:.2f}" for v in row[ks[0]]["per_scene"].values())
        print(line)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Acceptance figures for the shipped (homography-trained) VMatcher-T weights.

1. Held-out real photos under random homographies: ``vmatcher-hloc eval homography-folder`` (the package's
   :func:`~vmatcher_hloc.evaluation.evaluate_homography_folder`) on the held-out scenes of the training
   config (``data.holdout``; the photos are the config's ``data.sources``, with ``--data DIR`` in place of
   its folders): corner-error AUC@3/5/10 px of VMatcher vs OpenCV SIFT (ratio 0.8), same estimator.
2. Middlebury motorcycle (scikit-image): fraction of VMatcher matches within 1/3 px (and 1 px) of the
   ground-truth disparity (x_right = x_left - d, y_right = y_left), SIFT for reference; also for VMatcher's
   matches of highest confidence, as many as SIFT found (an equal-count comparison), and the 1/3 px gap to
   SIFT with its 95 % binomial interval ("ahead" only when the whole interval is above zero). At the
   original size and enlarged 2x (``--motorcycle-scales``; ``--homography-scale`` for part 1): both methods
   always see the same images.

    python benchmarks/bench_homography.py [--data DIR] [--variant T] [--weights shipped|random|official|PATH]
        [--pairs 100] [--size 256] [--subpixel MODE] [--homography-scale 1] [--motorcycle-scales 1 2]
        [--output out.json]

``--pairs 0`` runs the motorcycle only and needs no photo folder. For any other photo folder, use
``vmatcher-hloc eval homography-folder --images DIR`` directly.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_matchers import WEIGHTS_HELP, load_vmatcher  # noqa: E402
from vmatcher_hloc.evaluation import SiftPairs, VMatcherPairs, evaluate_homography_folder
from vmatcher_hloc.evaluation.matchers import LOWE_RATIO, sift_matches_by_ratio, to_uint8  # noqa: F401 (re-exported)
from vmatcher_hloc.model.fine import SUBPIXEL_MODES
from vmatcher_hloc.train.trainer import load_config, split_sources, use_photo_folders

ROOT = Path(__file__).resolve().parents[1]
SIFT_RATIOS = (0.5, 0.6, 0.7, 0.8)  # the motorcycle's operating points


def match_both(matcher, gray0: np.ndarray, gray1: np.ndarray, scale: float = 1.0,
               sift_ratios: tuple[float, ...] = (LOWE_RATIO,)) -> dict:
    """VMatcher and SIFT on the same images: two float HxW arrays in [0, 1] (sides multiples of 8), enlarged by
    ``scale`` with the package's preprocessing (``load_and_preprocess`` with ``resize_force``: INTER_CUBIC) when
    it is not 1; SIFT gets the 8-bit version of exactly what VMatcher sees. Keypoints come back in the original
    pixels. ``sift`` holds the matches at the first ratio, ``sift_by_ratio`` those at each."""
    from vmatcher_hloc.images import load_and_preprocess, to_original

    prepared = [load_and_preprocess(g, resize_max=round(max(g.shape) * scale), resize_force=scale != 1.0,
                                    name=f"image{i}") for i, g in enumerate((gray0, gray1))]
    t = time.perf_counter()
    m = VMatcherPairs(matcher)(*(p.tensor[0].numpy() for p in prepared))
    k0, k1, scores = m.keypoints0, m.keypoints1, m.scores
    t_vm = time.perf_counter() - t
    t = time.perf_counter()
    by_ratio = sift_matches_by_ratio(*(to_uint8(p.tensor) for p in prepared), sift_ratios)
    t_sift = time.perf_counter() - t
    back = [lambda k, i=i: to_original(k, prepared[i].scale).astype(np.float64) for i in (0, 1)]
    by_ratio = {r: (back[0](p0), back[1](p1)) for r, (p0, p1) in by_ratio.items()}
    return {"vmatcher": (back[0](k0), back[1](k1), scores), "sift": by_ratio[sift_ratios[0]],
            "sift_by_ratio": by_ratio, "seconds": {"vmatcher": t_vm, "sift": t_sift},
            "matched_size": list(prepared[0].tensor.shape[-2:])}


def held_out_split(config: str, data: list[Path] | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """The training config's held-out photos (from ``data`` in place of its folders) and its homography ranges."""
    cfg = load_config(ROOT / config)
    if data:
        use_photo_folders(cfg.data, data)
    missing = [s for s in cfg.data.sources if not str(s).startswith("skimage:") and not (ROOT / s).exists()]
    if missing:
        raise SystemExit(f"photo folder(s) {', '.join(map(str, missing))} not found: pass --data DIR "
                         "(or --pairs 0 for the motorcycle only)")
    _, val = split_sources(cfg.data, ROOT)
    return val, cfg.data.homography


def homography_benchmark(matcher, config: str, pairs: int, size: int, seed: int, estimator: str,
                         scale: float = 1.0, data: list[Path] | None = None) -> dict:
    """``eval homography-folder`` on the config's held-out photos, its homography ranges, VMatcher vs SIFT."""
    val, h = held_out_split(config, data)
    result = evaluate_homography_folder(val, {"vmatcher": VMatcherPairs(matcher), "sift": SiftPairs()}, pairs,
                                        (size, size), seed, h["max_angle"], h["scale_range"][1], scale=scale,
                                        estimators=(estimator,), example=None)
    res = {"pairs": pairs, "size": size, "scale": scale, "seed": seed, "estimator": estimator, "images": sorted(val)}
    for k, s in result.summary.items():
        e = s["estimators"][estimator]
        res[k] = {"auc@3": e["auc@3"], "auc@5": e["auc@5"], "auc@10": e["auc@10"],
                  "median_corner_error": e["median_error"], "mean_matches": s["matches_mean"],
                  "seconds_per_pair": s["match_s_mean"]}
    return res


def _bilinear(disp: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = disp.shape
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    out = np.full(len(x), np.inf)
    x0, y0, fx, fy = x0[ok], y0[ok], x[ok] - x0[ok], y[ok] - y0[ok]
    out[ok] = (disp[y0, x0] * (1 - fx) * (1 - fy) + disp[y0, x0 + 1] * fx * (1 - fy)
               + disp[y0 + 1, x0] * (1 - fx) * fy + disp[y0 + 1, x0 + 1] * fx * fy)
    return out


def _disparity_stats(k0: np.ndarray, k1: np.ndarray, disp: np.ndarray) -> dict:
    d = _bilinear(disp, k0[:, 0], k0[:, 1])
    valid = np.isfinite(d)
    err = np.linalg.norm(k1[valid] - np.stack([k0[valid, 0] - d[valid], k0[valid, 1]], 1), axis=1)
    return {"matches": int(len(k0)), "with_gt": int(valid.sum()),
            "within_1/3px": float((err < 1 / 3).mean()) if len(err) else 0.0,
            "within_1px": float((err < 1).mean()) if len(err) else 0.0,
            "median_error": float(np.median(err)) if len(err) else float("inf")}


def proportion_gap(a: dict, b: dict, key: str = "within_1/3px") -> dict:
    """a[key] - b[key] with the half-width of its 95 % interval (normal approximation of two independent
    binomial proportions over the matches with ground truth). Matches of one pair are not independent
    trials, so the interval is, if anything, too narrow: a gap inside it is a tie."""
    pa, pb, na, nb = a[key], b[key], max(a["with_gt"], 1), max(b["with_gt"], 1)
    half = 1.96 * float(np.sqrt(pa * (1 - pa) / na + pb * (1 - pb) / nb))
    gap = pa - pb
    return {"gap": gap, "ci95_half_width": half, "verdict": "ahead" if gap > half else "behind" if gap < -half else "tie"}


def motorcycle_benchmark(matcher, scale: float = 1.0, sift_ratios: tuple[float, ...] = SIFT_RATIOS) -> dict:
    """The pair cropped to multiples of 8 and matched by both methods at ``scale`` (``match_both``), scored in
    the original pixels, where the ground truth lives. ``operating_points``: SIFT at each ratio against
    VMatcher's matches of highest score, as many as SIFT keeps (a stricter ratio makes SIFT more precise)."""
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    h, w = left.shape[0] // 8 * 8, left.shape[1] // 8 * 8  # crop (no resize: the GT stays valid)
    grays = [cv2.cvtColor(im[:h, :w], cv2.COLOR_RGB2GRAY).astype(np.float32) / 255 for im in (left, right)]
    disp = disp[:h, :w].astype(np.float64)
    both = match_both(matcher, *grays, scale, (LOWE_RATIO, *sorted(set(sift_ratios) - {LOWE_RATIO})))
    (k0, k1, scores), (p0, p1) = both["vmatcher"], both["sift"]
    order = np.argsort(-scores, kind="stable")
    top = order[:len(p0)]  # as many matches as SIFT, by confidence
    res = {"scale": scale, "size": [h, w], "matched_size": both["matched_size"],
           "vmatcher": _disparity_stats(k0, k1, disp), "sift": _disparity_stats(p0, p1, disp),
           "vmatcher_top_sift_count": _disparity_stats(k0[top], k1[top], disp)}
    res["gap_to_sift_1/3px"] = proportion_gap(res["vmatcher"], res["sift"])
    res["gap_to_sift_1/3px_equal_count"] = proportion_gap(res["vmatcher_top_sift_count"], res["sift"])
    res["operating_points"] = []
    for ratio, (q0, q1) in sorted(both["sift_by_ratio"].items()):
        sift, vm = _disparity_stats(q0, q1, disp), _disparity_stats(k0[order[:len(q0)]], k1[order[:len(q0)]], disp)
        res["operating_points"].append({"sift_ratio": ratio, "sift": sift, "vmatcher_top": vm,
                                        "gap_1/3px": proportion_gap(vm, sift)})
    return res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default="T", help="T, B, T-Bi or B-Bi (or vmatcher-t, ...); default T")
    parser.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    parser.add_argument("--config", default="configs/train_homography_t.yaml", help="for the held-out split")
    parser.add_argument("--data", type=Path, nargs="+", default=None,
                        help="photo folder(s) in place of the config's (default: data/ in the repository root)")
    parser.add_argument("--pairs", type=int, default=100, help="0: the motorcycle only")
    parser.add_argument("--size", type=int, nargs="+", default=[256])
    parser.add_argument("--seed", type=int, default=777, help="differs from the training validation seed")
    parser.add_argument("--estimator", choices=["opencv", "poselib"], default="opencv")
    parser.add_argument("--precision", default="fp32")
    parser.add_argument("--subpixel", choices=SUBPIXEL_MODES,
                        help="sub-pixel refinement (default: the one the weights record, else reference)")
    parser.add_argument("--homography-scale", type=float, default=1.0,
                        help="enlarge the homography pairs by this factor before matching (both methods)")
    parser.add_argument("--motorcycle-scales", type=float, nargs="+", default=[1.0, 2.0],
                        help="enlarge the stereo pair by these factors before matching (both methods)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--output")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    matcher = load_vmatcher(args.variant, args.weights, device="cpu", precision=args.precision,
                            subpixel=args.subpixel)
    result = {"variant": matcher.variant, "weights": matcher.weights, "precision": args.precision,
              "subpixel": matcher.net.config.fine.subpixel,
              "homography": [homography_benchmark(matcher, args.config, args.pairs, s, args.seed, args.estimator,
                                                   args.homography_scale, args.data)
                             for s in args.size if args.pairs > 0],
              "motorcycle": [motorcycle_benchmark(matcher, f) for f in args.motorcycle_scales]}
    print(f"VMatcher-{matcher.variant} weights {matcher.weights}, {args.precision}, sub-pixel refinement: "
          f"{result['subpixel']}")
    for r in result["homography"]:
        print(f"held-out homographies, {r['pairs']} pairs at {r['size']}px, matched at x{r['scale']:g} "
              f"({r['estimator']} RANSAC 3 px):")
        for k in ("vmatcher", "sift"):
            v = r[k]
            print(f"  {k:9s} AUC@3/5/10 {v['auc@3']:.3f} / {v['auc@5']:.3f} / {v['auc@10']:.3f}  median err "
                  f"{v['median_corner_error']:.2f} px  matches {v['mean_matches']:.0f}  {v['seconds_per_pair']:.2f} s/pair")
    for m in result["motorcycle"]:
        print(f"Middlebury motorcycle {m['size'][1]}x{m['size'][0]}, matched at "
              f"{m['matched_size'][1]}x{m['matched_size'][0]} (x{m['scale']:g}), both methods:")
        for k, label in (("vmatcher", "vmatcher"), ("vmatcher_top_sift_count", "vmatcher, top by score"),
                         ("sift", "sift")):
            v = m[k]
            print(f"  {label:9s} {v['matches']} matches, within 1/3 px {v['within_1/3px']:.3f}, within 1 px "
                  f"{v['within_1px']:.3f}, median error {v['median_error']:.2f} px")
        for key, label in (("gap_to_sift_1/3px", "all matches"), ("gap_to_sift_1/3px_equal_count", "top by score")):
            g = m[key]
            print(f"  within 1/3 px, vmatcher ({label}) - sift: {g['gap']:+.3f} +- {g['ci95_half_width']:.3f} "
                  f"(95 %, binomial): {g['verdict']}")
        print("  operating points (SIFT ratio: SIFT vs VMatcher's top matches by score, as many; within 1/3 px):")
        for op in m["operating_points"]:
            g = op["gap_1/3px"]
            print(f"    ratio {op['sift_ratio']:.1f}: {op['sift']['matches']} matches, sift {op['sift']['within_1/3px']:.3f}"
                  f", vmatcher {op['vmatcher_top']['within_1/3px']:.3f}: {g['gap']:+.3f} +- {g['ci95_half_width']:.3f} "
                  f"{g['verdict']}")
    if args.output:
        Path(args.output).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

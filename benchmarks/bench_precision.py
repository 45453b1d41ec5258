"""bf16 vs fp32 with the same weights: how many fp32 matches bf16 reproduces, and GT accuracy of each.

    python benchmarks/bench_precision.py [--model vmatcher-t] [--weights PATH] [--opt]

A fp32 match counts as reproduced when bf16 has a match whose two keypoints are each within 1 px of it.
Pairs: the Middlebury motorcycle (scikit-image, with GT disparity) and, when ../shared is present, the
lightglue_assets pairs and two Sacre Coeur pairs, all at 640 px long side.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

from vmatcher_hloc import load_model
from vmatcher_hloc.demo import evaluate, stereo_pair
from vmatcher_hloc.images import load_grayscale

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SHARED_PAIRS = [("lightglue_assets/DSC_0410.JPG", "lightglue_assets/DSC_0411.JPG"),
                ("lightglue_assets/sacre_coeur1.jpg", "lightglue_assets/sacre_coeur2.jpg"),
                ("sacre_coeur/mapping/02928139_3448003521.jpg", "sacre_coeur/mapping/03903474_1471484089.jpg"),
                ("sacre_coeur/mapping/10265353_3838484249.jpg", "sacre_coeur/mapping/17295357_9106075285.jpg")]


def reproduced(ref: dict, other: dict, tol: float = 1.0) -> float:
    """Fraction of ``ref`` matches with a match in ``other`` whose both ends are within ``tol`` px."""
    if len(ref["scores"]) == 0:
        return float("nan")
    if len(other["scores"]) == 0:
        return 0.0
    d0 = np.linalg.norm(ref["keypoints0"][:, None] - other["keypoints0"][None], axis=-1)
    d1 = np.linalg.norm(ref["keypoints1"][:, None] - other["keypoints1"][None], axis=-1)
    return float(((d0 <= tol) & (d1 <= tol)).any(1).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="vmatcher-t")
    parser.add_argument("--weights", default=None)
    parser.add_argument("--opt", action="store_true")
    parser.add_argument("--resize-max", type=int, default=640)
    args = parser.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        matchers = {p: load_model(args.model, args.weights, device="cpu", precision=p, opt=args.opt)
                    for p in ("fp32", "bf16")}
    print(f"model {args.model} (weights: {matchers['fp32'].weights}), opt={args.opt}, "
          f"resize_max={args.resize_max}")
    left, right, disparity = stereo_pair()
    pairs = [("motorcycle", left, right)]
    for a, b in SHARED_PAIRS:
        if (SHARED / a).exists() and (SHARED / b).exists():
            pairs.append((Path(a).stem + "/" + Path(b).stem, load_grayscale(SHARED / a), load_grayscale(SHARED / b)))
    fractions = []
    for name, im0, im1 in pairs:
        out = {p: m.match(im0, im1, args.resize_max) for p, m in matchers.items()}
        frac = reproduced(out["fp32"], out["bf16"])
        fractions.append(frac)
        line = (f"{name:45s} fp32 {len(out['fp32']['scores']):5d} matches, bf16 {len(out['bf16']['scores']):5d}; "
                f"fp32 matches reproduced by bf16 within 1 px: {frac:.1%}")
        if name == "motorcycle":
            gt = {p: evaluate(o, disparity) for p, o in out.items()}
            line += "".join(f"\n{'':45s} {p}: within 1 px of GT {g['within_1px']:.1%}, 3 px {g['within_3px']:.1%}, "
                            f"median {g['median_error_px']:.2f} px" for p, g in gt.items())
        print(line, flush=True)
    print(f"mean reproduced fraction over {len(fractions)} pairs: {np.nanmean(fractions):.1%}")


if __name__ == "__main__":
    main()

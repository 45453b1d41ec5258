"""bf16 vs fp32 with the same weights: how many fp32 matches bf16 reproduces, and GT accuracy of each.

    python benchmarks/bench_precision.py [--variant T] [--weights shipped|random|official|PATH] [--opt] [--data DIR]

A fp32 match counts as reproduced when bf16 has a match whose two keypoints are each within 1 px of it.
Pairs: the Middlebury motorcycle (scikit-image, with GT disparity) and, when the photo folder ``--data``
(default: data/ in the repository root) holds them, the lightglue_assets pairs and two Sacre Coeur pairs
(``DIR/lightglue_assets/...``, ``DIR/sacre_coeur/mapping/...``, read from their files as hloc does), all at
640 px long side.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from vmatcher_hloc.demo import evaluate, stereo_pair

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_matchers import WEIGHTS_HELP, load_vmatcher, matcher_label  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PHOTO_PAIRS = [("lightglue_assets/DSC_0410.JPG", "lightglue_assets/DSC_0411.JPG"),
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
    parser.add_argument("--variant", default="T", help="T, B, T-Bi or B-Bi (or vmatcher-t, ...); default T")
    parser.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    parser.add_argument("--opt", action="store_true")
    parser.add_argument("--resize-max", type=int, default=640)
    parser.add_argument("--data", type=Path, default=ROOT / "data",
                        help="photo folder with the real pairs (default: data/ in the repository root)")
    args = parser.parse_args()
    matchers = {p: load_vmatcher(args.variant, args.weights, device="cpu", precision=p, opt=args.opt)
                for p in ("fp32", "bf16")}
    print(f"{matcher_label(matchers['fp32'])}, opt={args.opt}, resize_max={args.resize_max}")
    left, right, disparity = stereo_pair()
    pairs = [("motorcycle", left, right)]
    for a, b in PHOTO_PAIRS:
        if (args.data / a).exists() and (args.data / b).exists():
            pairs.append((Path(a).stem + "/" + Path(b).stem, args.data / a, args.data / b))  # match() reads them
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

"""Does the sub-pixel step help? Stage-1 vs final keypoint errors of VMatcher on held-out homographies.

For every match, the ground-truth position of image 0's keypoint in image 1 is H(k0); the stage-1 keypoint
(``mkpts1_c`` after fine matching) and the final one (``mkpts1_f`` = stage 1 + the offset E of the sub-pixel
step: the reference's 3x3 soft-argmax, or ``--subpixel softargmax``)
are compared with it. Printed: median error and the share within 1/3 px and 1 px with and without stage 2,
the mean |E| (px), and the correlation between E and the residual it should predict (GT - stage 1), per axis.

    python benchmarks/stage2_activity.py [--weights PATH] [--pairs 30] [--size 256] [--subpixel MODE]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from vmatcher_hloc import load_model  # noqa: E402
from vmatcher_hloc.model.fine import SUBPIXEL_MODES  # noqa: E402
from vmatcher_hloc.train.datasets import HomographyConfig, HomographyDataset  # noqa: E402
from vmatcher_hloc.train.trainer import load_config, split_sources  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None, help="default: the shipped vmatcher-t weights")
    parser.add_argument("--config", default="configs/train_homography_t.yaml", help="held-out split and warps")
    parser.add_argument("--pairs", type=int, default=30)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--subpixel", choices=SUBPIXEL_MODES,
                        help="the sub-pixel step to measure (default: the one the weights record)")
    args = parser.parse_args()
    cfg = load_config(ROOT / args.config)
    _, held_out = split_sources(cfg.data, ROOT)
    hcfg = HomographyConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.data.homography.items()})
    hcfg.size = (args.size, args.size)
    dataset = HomographyDataset(held_out, hcfg, length=args.pairs, seed=args.seed)
    matcher = load_model("vmatcher-t", weights=args.weights, precision="fp32", subpixel=args.subpixel)
    mode = matcher.net.config.fine.subpixel
    residual, offset = [], []
    for i in range(len(dataset)):
        sample = dataset[i]
        out = matcher.forward(sample["image0"][None], sample["image1"][None], return_conf_matrix=False)
        k0 = out["mkpts0_f"].double().numpy()
        gt = np.c_[k0, np.ones(len(k0))] @ sample["H_0to1"].double().numpy().T
        gt = gt[:, :2] / gt[:, 2:]
        stage1, final = out["mkpts1_c"].double().numpy(), out["mkpts1_f"].double().numpy()
        keep = np.abs(gt - stage1).max(1) < 1.0  # stage 1 picked the right pixel (or a neighbour)
        residual.append((gt - stage1)[keep])
        offset.append((final - stage1)[keep])
    residual, offset = np.concatenate(residual), np.concatenate(offset)
    print(f"# {matcher!r}; {len(dataset)} held-out pairs at {args.size} px; {len(residual)} matches whose "
          f"stage-1 keypoint is within 1 px of the ground truth; sub-pixel step: {mode}")
    for name, err in (("stage 1 only", np.linalg.norm(residual, axis=1)),
                      (f"with {mode}", np.linalg.norm(residual - offset, axis=1))):
        print(f"{name:13s}: median error {np.median(err):.3f} px, within 1/3 px {np.mean(err < 1 / 3):.3f}, "
              f"within 1 px {np.mean(err < 1):.3f}")
    corr = [np.corrcoef(offset[:, a], residual[:, a])[0, 1] for a in (0, 1)]
    print(f"sub-pixel offset E: mean |E| {np.abs(offset).mean():.3f} px; corr(E, GT - stage 1): x {corr[0]:.3f}, "
          f"y {corr[1]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

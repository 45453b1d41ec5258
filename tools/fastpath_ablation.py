"""Which CPU fast paths pay: end-to-end T-Opt time at 640x480 with each one switched off in turn.

Interleaved in one process (each round runs every configuration once), median of ``--runs`` rounds.

    python tools/fastpath_ablation.py --precision fp32 --runs 5
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

import vmatcher_hloc
from vmatcher_hloc.model import kernels


def pair(w: int, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    import cv2
    from skimage import data

    img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)
    a = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    b = cv2.resize(img[16:, 24:], (w, h), interpolation=cv2.INTER_AREA)
    return [torch.from_numpy(x.astype(np.float32) / 255)[None, None] for x in (a, b)]


def configure(off: str | None) -> None:
    """All optional backends on, except ``off`` (a backend name, or "all" for the PyTorch-only path)."""
    kernels.reset()
    kernels.set_mode("torch" if off == "all" else "auto")
    if off not in (None, "all"):
        kernels.disable(off, "switched off for the ablation")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--precision", default="fp32")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--size", default="640x480")
    p.add_argument("--full", action="store_true", help="dual-softmax coarse matching instead of Opt")
    args = p.parse_args()
    torch.set_num_threads(2)
    w, h = map(int, args.size.split("x"))
    m = vmatcher_hloc.load_model("vmatcher-t", weights="shipped", precision=args.precision, opt=not args.full)
    im0, im1 = pair(w, h)
    configs = [None, *(b for b in kernels.BACKENDS if kernels.BACKENDS[b].device == "cpu"), "all"]
    times: dict = {c: [] for c in configs}
    counts = {}
    for c in configs:  # warm-up (compiles the kernels)
        configure(c)
        counts[c] = len(m.match_tensors(im0, im1)["scores"])
    for _ in range(args.runs):
        for c in configs:
            configure(c)
            t = time.perf_counter()
            m.match_tensors(im0, im1)
            times[c].append(time.perf_counter() - t)
    base = statistics.median(times[None])
    print(f"T-{'full' if args.full else 'Opt'} {args.precision} {args.size}, median of {args.runs} interleaved runs")
    for c in configs:
        med = statistics.median(times[c])
        print(f"{'all fast paths' if c is None else 'without ' + c:<24} {med:7.3f} s  "
              f"{(med / base - 1) * 100:+6.1f}%  matches {counts[c]}")


if __name__ == "__main__":
    main()

"""The fine preprocess with few windows: the dense half map against ``FinePreprocess.half_map_at`` (the
half-resolution convs on one 10 x 10 crop per window). Sets ``CROP_PIXELS_PER_WINDOW`` in
vmatcher_hloc/model/fine.py.

One image at ``--size`` (random features of the real shapes, BN-fused random weights, fp32, channels-last),
windows at ``--windows`` random cells: median ms of both, their ratio, the pixels per window, and the largest
difference of the windows (float32 rounding expected):

    python benchmarks/bench_fine_crops.py --size 1024x768 --windows 250 500 1000 2000 3000
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vmatcher_hloc.model.fine import FinePreprocess, upsampled_windows  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="1024x768")
    parser.add_argument("--windows", type=int, nargs="+", default=[250, 500, 1000, 2000, 3000])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    width, height = map(int, args.size.split("x"))
    grid = (height // 8, width // 8)
    fmt = torch.channels_last
    net = FinePreprocess().eval()
    net.fuse()
    net = net.to(memory_format=fmt)
    feat_c = torch.randn(1, 256, *grid).contiguous(memory_format=fmt)
    x2 = torch.randn(1, 128, grid[0] * 2, grid[1] * 2).contiguous(memory_format=fmt)
    x1 = torch.randn(1, 64, grid[0] * 4, grid[1] * 4).contiguous(memory_format=fmt)

    def median_ms(fn) -> float:
        fn()
        times = []
        for _ in range(args.runs):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return statistics.median(times) * 1e3

    print(f"# {args.threads} threads, {args.size}, fp32, medians of {args.runs}")
    print("| windows | half-res pixels per window | dense ms | crops ms | crops / dense | max window difference |")
    print("|---|---|---|---|---|---|")
    with torch.inference_mode():
        dense = net.half_map(feat_c, x2, x1)
        dense_ms = median_ms(lambda: net.half_map(feat_c, x2, x1))
        for count in args.windows:
            cells = torch.randperm(grid[0] * grid[1])[:count]
            b = torch.zeros(count, dtype=torch.long)
            crops_ms = median_ms(lambda: net.half_map_at(feat_c, x2, x1, b, cells, grid[1]))
            crops = net.half_map_at(feat_c, x2, x1, b, cells, grid[1])
            diff = max(float((upsampled_windows(dense, b, cells, grid[1], size, 8, pad)
                              - upsampled_windows(crops, b, cells, grid[1], size, 8, pad)).abs().max())
                       for size, pad in ((8, 0), (10, 1)))
            print(f"| {count} | {x1.shape[2] * x1.shape[3] / count:.0f} | {dense_ms:.0f} | {crops_ms:.0f} | "
                  f"{crops_ms / dense_ms:.2f} | {diff:.1e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Time the blockwise coarse selection (``CoarseMatching.select_chunked``) on synthetic features.

    python benchmarks/bench_coarse.py [--grids 60x80 111x148] [--scale 3.0] [--runs 5] [--precision fp32]

The features are a shared random base plus noise, times ``--scale``: larger scales give sharper logits,
whose exps mostly underflow (the case the logsumexp clamp is for). Prints median / min ms per mode (full
dual softmax and Opt logits, under bf16 autocast or in fp32 as the CPU inference runs) and the number of
matches, and the time of the similarity products alone (each mode's GEMMs, the floor of the selection).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

# torch's and numba's OpenMP threads must not spin-wait (idle workers starve the kernels that run next); this
# has to be chosen before torch is imported
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from vmatcher_hloc.config import get_config  # noqa: E402
from vmatcher_hloc.model.coarse import CoarseMatching  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grids", nargs="+", default=["60x80", "111x148"], help="coarse grids HxW")
    parser.add_argument("--scale", type=float, default=3.0)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--precision", choices=["bf16", "fp32"], default="bf16")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    for grid in args.grids:
        hw = tuple(int(v) for v in grid.split("x"))
        length = hw[0] * hw[1]
        base = torch.randn(1, length, 256, generator=g)
        f0, f1 = ((base + 0.5 * torch.randn(1, length, 256, generator=g)) * args.scale for _ in range(2))
        for mode, opt in (("full", False), ("opt", True)):
            matching = CoarseMatching(get_config("T", opt=opt).coarse)

            def products() -> None:
                a, b = matching._operand(f0), matching._operand(f1)
                for start in range(0, length, matching.chunk_rows):
                    matching._product(a[:, start:start + matching.chunk_rows], b, as_float=not opt)

            with (torch.inference_mode(),
                  torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.precision == "bf16")):
                out = matching.select_chunked(f0, f1, hw, hw)
                for name, fn in (("", lambda: matching.select_chunked(f0, f1, hw, hw)), (" products", products)):
                    fn()
                    times = []
                    for _ in range(args.runs):
                        t = time.perf_counter()
                        fn()
                        times.append(time.perf_counter() - t)
                    print(f"{grid} {args.precision} {mode}{name}: median {statistics.median(times) * 1e3:.0f} ms, "
                          f"min {min(times) * 1e3:.0f} ms" + ("" if name else f", {len(out['i_ids'])} matches"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

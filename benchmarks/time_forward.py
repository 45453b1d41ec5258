"""Wall-clock and CPU time of ``Matcher.match_tensors`` on one pair, per run (for A/B runs of two checkouts).

    PYTHONPATH=<checkout> python benchmarks/time_forward.py --model vmatcher-t --opt --runs 12

Prints every run as wall/CPU milliseconds, then the median and minimum wall time. The CPU time shows how
much of a slow run was the machine (on a shared VM the same forward varies in CPU time too). Uses two
consecutive TUM frames from ../shared when present, else a scikit-image photo and a warped copy.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported (see README, Performance)

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_matchers import load_pair  # noqa: E402

from vmatcher_hloc import load_model  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="vmatcher-t")
    parser.add_argument("--weights", default=None)
    parser.add_argument("--opt", action="store_true")
    parser.add_argument("--precision", default="bf16", choices=("fp32", "bf16"))
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--runs", type=int, default=12)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.split("x"))
    image0, image1, source = load_pair(width, height, "freiburg" if width <= 640 else "sceaux")
    matcher = load_model(args.model, weights=args.weights, device="cpu", precision=args.precision, opt=args.opt)
    t0, t1 = (torch.from_numpy(im)[None, None] for im in (image0, image1))
    for _ in range(2):
        out = matcher.match_tensors(t0, t1)
    walls, cpus = [], []
    for _ in range(args.runs):
        wall, cpu = time.perf_counter(), time.process_time()
        out = matcher.match_tensors(t0, t1)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    print(f"# {matcher!r}, {source} at {args.size}, {args.threads} threads, {len(out['scores'])} matches")
    print(" ".join(f"{w * 1e3:.0f}/{c * 1e3:.0f}" for w, c in zip(walls, cpus)))
    print(f"median {statistics.median(walls) * 1e3:.0f} ms, min {min(walls) * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

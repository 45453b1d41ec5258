"""Wall-clock and CPU time of ``Matcher.match_tensors`` on one pair, per run (for A/B runs of two checkouts).

    PYTHONPATH=<checkout> python benchmarks/time_forward.py --variant T --opt --runs 12 [--data DIR]

Prints every run as wall/CPU milliseconds, then the median and minimum wall time. The CPU time shows how
much of a slow run was the machine (on a shared VM the same forward varies in CPU time too). Uses the pair of
``bench_matchers.py`` (two TUM frames from the photo folder ``--data``, default data/ in the repository root,
at 640 px or less, two Sceaux castle photos above), else a scikit-image photo and a shifted crop.
Works with the current API and the older one (``load_model(name, weights=None)``) alike, like
``bench_matchers.py`` (``load_vmatcher``), so one script times both checkouts.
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_matchers import DATA, WEIGHTS_HELP, load_pair, load_vmatcher, package_label  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default="T", help="T, B, T-Bi or B-Bi (or vmatcher-t, ...); default T")
    parser.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    parser.add_argument("--opt", action="store_true")
    parser.add_argument("--precision", default="bf16", choices=("fp32", "bf16"))
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--runs", type=int, default=12)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--data", type=Path, default=DATA,
                        help="photo folder with freiburg/ and sceaux_castle/ (default: data/ in the repository root)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.split("x"))
    image0, image1, source = load_pair(width, height, "freiburg" if width <= 640 else "sceaux", args.data)
    matcher = load_vmatcher(args.variant, args.weights, device="cpu", precision=args.precision, opt=args.opt)
    t0, t1 = (torch.from_numpy(im)[None, None] for im in (image0, image1))
    for _ in range(2):
        out = matcher.match_tensors(t0, t1)
    walls, cpus = [], []
    for _ in range(args.runs):
        wall, cpu = time.perf_counter(), time.process_time()
        out = matcher.match_tensors(t0, t1)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    print(f"# {matcher!r}, {source} at {args.size}, {args.threads} threads, {len(out['scores'])} matches; "
          f"{package_label()}")
    print(" ".join(f"{w * 1e3:.0f}/{c * 1e3:.0f}" for w, c in zip(walls, cpus)))
    print(f"median {statistics.median(walls) * 1e3:.0f} ms, min {min(walls) * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Time the selective-scan implementations at VMatcher's size (one 640x480 pair at 1/8: L = 4800 tokens).

    MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=17179869184 python benchmarks/bench_scan.py

(from the repository root with the package installed, or with PYTHONPATH=.)

Prints median / min ms over ``--repeats`` runs (after one warm-up, which includes numba's JIT or cache load)
and the max error relative to the sequential reference, for mild decays (A = -(1..16), the reference's
dt_proj bias initialisation, the bias applied twice as the model does) and large decays (A x100, large deltas), then forward+backward of
the chunked path at a training size. Wall times are noisy when other processes share the CPU; with
``--threads 1`` the process CPU time is a contention-free estimate.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from vmatcher_hloc.model import scan


def make_inputs(b: int, d: int, n: int, l: int, regime: str, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    A = -torch.arange(1, n + 1, dtype=torch.float32).repeat(d, 1)
    dt = torch.exp(torch.rand(d, generator=g) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
    bias = dt + torch.log(-torch.expm1(-dt))  # inverse softplus (dt_proj.bias init)
    delta = 0.1 * torch.randn(b, d, l, generator=g) + bias[:, None]  # dt_proj output, bias included
    if regime == "large":
        A = A * 100
        delta = 2.0 + 3.0 * torch.randn(b, d, l, generator=g)
    return dict(u=torch.randn(b, d, l, generator=g), delta=delta, A=A, B=torch.randn(b, n, l, generator=g),
                C=torch.randn(b, n, l, generator=g), D=torch.ones(d), delta_bias=bias)


def timeit(fn, repeats: int) -> tuple[float, float, float]:
    """(median wall ms, min wall ms, median process-CPU ms). With one thread the CPU time is what the run
    costs without contention (it excludes time spent waiting for a core that others hold)."""
    fn()
    ts, cs = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return statistics.median(ts) * 1e3, min(ts) * 1e3, statistics.median(cs) * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--b", type=int, default=2)
    p.add_argument("--d", type=int, default=128)
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--l", type=int, default=4800)
    p.add_argument("--l-train", type=int, default=1600)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--threads", type=int, default=None, help="torch (and numba) threads; default: torch's")
    p.add_argument("--impls", default="numba,chunked,ref")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"b={args.b} d={args.d} n={args.n} l={args.l}, {torch.get_num_threads()} threads, "
          f"{args.repeats} repeats (after 1 warm-up)")
    for regime in ("mild", "large"):
        x = make_inputs(args.b, args.d, args.n, args.l, regime, args.seed)
        with torch.no_grad():
            ref = scan.selective_scan_ref(**x)
            for impl in args.impls.split(","):
                y = scan.selective_scan(**x, impl=impl)
                err = ((y - ref).abs().max() / ref.abs().max()).item()
                med, mn, cpu = timeit(lambda: scan.selective_scan(**x, impl=impl), args.repeats)
                print(f"{regime:5s} decay  {impl:8s} forward  median {med:7.1f} ms  min {mn:7.1f} ms  "
                      f"(cpu {cpu:7.1f} ms)  max rel err vs ref {err:.1e}  "
                      f"finite={bool(torch.isfinite(y).all())}")
    for regime in ("mild", "large"):
        x = make_inputs(args.b, args.d, args.n, args.l_train, regime, args.seed)
        leaves = {k: v.requires_grad_() for k, v in x.items()}
        w = torch.randn_like(x["u"])

        def step():
            for t in leaves.values():
                t.grad = None
            (scan.selective_scan(**leaves, impl="chunked") * w).sum().backward()

        fwd = timeit(lambda: scan.selective_scan(**leaves, impl="chunked"), args.repeats)
        both = timeit(step, args.repeats)
        for name, (med, mn, cpu) in (("forward (graph)", fwd), ("forward+backward", both)):
            print(f"{regime:5s} decay  chunked  l={args.l_train} {name:16s}  median {med:7.1f} ms  "
                  f"min {mn:7.1f} ms  (cpu {cpu:7.1f} ms)")


if __name__ == "__main__":
    main()

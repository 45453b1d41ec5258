"""Per-stage runtime breakdown of the VMatcher forward (torch.profiler), like the paper's runtime figure.

Stages are labelled with ``torch.profiler.record_function`` through forward hooks on the modules:
backbone, each layer type of the stack (mamba_v, mamba_v_s, mlp, self, cross), the selective scan (inside
the Mamba layers), coarse matching, fine preprocess and fine matching; "other" is the rest of the forward
(token reshapes, norms, NaN checks). Times are CPU wall time per forward (ms), mean over ``--runs``.

    python benchmarks/profile_stages.py --variant T --precision bf16 --sizes 320x240 640x480 1184x888

Images: the first two TUM frames of ``DIR/freiburg`` in the photo folder ``--data DIR`` (default: data/ in the
repository root), else a scikit-image photo and a shifted crop, resized to each size.

Weights: ``--weights`` (shipped, random, official or a path); by default the ones shipped with the package
for VMatcher-T, random for the variants that ship none (VMatcher-B). The coarse
threshold defaults to "all mutual nearest neighbours" (a realistic number of matches even with random
weights, and the most fine-stage work); ``--thr`` sets it.
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time
from pathlib import Path

# Two OpenMP runtimes share this process (torch's and the one numba's scan kernel uses); with their default
# spin-waiting, idle workers of one starve the other on a small CPU. Passive waiting must be chosen before torch
# is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_matchers import WEIGHTS_HELP, load_vmatcher  # noqa: E402
from vmatcher_hloc.model import kernels, mamba  # noqa: E402
from vmatcher_hloc.model.blocks import Block  # noqa: E402

STAGES = ("backbone", "mamba_v", "mamba_v_s", "selective_scan", "mlp", "self", "cross", "coarse_matching",
          "fine_preprocess", "fine_matching")
DATA = Path(__file__).resolve().parents[1] / "data"  # default photo folder (--data)


def load_pair(width: int, height: int, data: str | os.PathLike = DATA) -> tuple[torch.Tensor, torch.Tensor]:
    """Two consecutive real frames (``data/freiburg``, else scikit-image photos) resized to width x height."""
    import cv2

    frames = sorted((Path(data) / "freiburg").glob("*.png"))
    if len(frames) >= 2:
        images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in frames[:2]]
    else:
        from skimage import color, data

        images = [(color.rgb2gray(data.astronaut()) * 255).astype(np.uint8),
                  (color.rgb2gray(data.astronaut()[8:, 12:]) * 255).astype(np.uint8)]
    out = [cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA) for img in images]
    return tuple(torch.from_numpy(img).float()[None, None] / 255 for img in out)


class StageLabels:
    """Forward hooks that wrap chosen modules in ``record_function(label)`` ranges."""

    def __init__(self, net: nn.Module):
        self.handles, self.stack = [], []
        self._wrap(net.backbone, "backbone")
        for block in net.vim_layers:
            assert isinstance(block, Block)
            self._wrap(block, block.kind)
        for name in ("coarse_matching", "fine_preprocess", "fine_matching"):
            self._wrap(getattr(net, name), name)
        self.methods = []
        for method in ("half_maps", "windows"):  # the blocked inference path calls these, not forward
            if hasattr(net.fine_preprocess, method):
                self._wrap_method(net.fine_preprocess, method, "fine_preprocess")
        self.scan = mamba.selective_scan

        def labelled_scan(*args, **kwargs):
            with torch.profiler.record_function("selective_scan"):
                return self.scan(*args, **kwargs)

        mamba.selective_scan = labelled_scan

    def _wrap(self, module: nn.Module, label: str) -> None:
        def enter(mod, args):
            rf = torch.profiler.record_function(label)
            rf.__enter__()
            self.stack.append(rf)

        def leave(mod, args, out):
            self.stack.pop().__exit__(None, None, None)

        self.handles += [module.register_forward_pre_hook(enter), module.register_forward_hook(leave)]

    def _wrap_method(self, obj: object, method: str, label: str) -> None:
        original = getattr(obj, method)

        def labelled(*args, **kwargs):
            with torch.profiler.record_function(label):
                return original(*args, **kwargs)

        setattr(obj, method, labelled)
        self.methods.append((obj, method))

    def remove(self) -> None:
        for h in self.handles:
            h.remove()
        for obj, method in self.methods:
            delattr(obj, method)  # the class's method again
        mamba.selective_scan = self.scan


def profile_forward(matcher, image0: torch.Tensor, image1: torch.Tensor, runs: int = 3) -> dict[str, float]:
    """ms per forward of each stage (profiler) and of the whole forward ('total', timed without profiler)."""
    kwargs = {"return_conf_matrix": False} if "return_conf_matrix" in inspect.signature(matcher.forward).parameters else {}
    matcher.forward(image0, image1, **kwargs)  # warm-up
    walls = []
    for _ in range(runs):
        start = time.perf_counter()
        out = matcher.forward(image0, image1, **kwargs)
        walls.append(time.perf_counter() - start)
    labels = StageLabels(matcher.net)
    try:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(runs):
                with torch.profiler.record_function("forward"):
                    matcher.forward(image0, image1, **kwargs)
    finally:
        labels.remove()
    totals = {e.key: e.cpu_time_total / 1e3 / runs for e in prof.key_averages() if e.key in STAGES + ("forward",)}
    result = {s: totals.get(s, 0.0) for s in STAGES}
    nested = result["selective_scan"]  # inside mamba_v / mamba_v_s
    result["other"] = totals.get("forward", 0.0) - sum(v for k, v in result.items() if k != "selective_scan")
    result["selective_scan"] = nested
    result["total"] = float(np.median(walls)) * 1e3
    result["matches"] = float(len(out["mkpts0_f"]))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="T", help="T, B, T-Bi or B-Bi (or vmatcher-t, ...); default T")
    parser.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    parser.add_argument("--opt", action="store_true")
    parser.add_argument("--precision", default="bf16", choices=("fp32", "bf16"))
    parser.add_argument("--sizes", nargs="+", default=["320x240", "640x480", "1184x888"])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--thr", type=float, default=None, help="coarse threshold (default: all mutual NNs)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--kernels", default="auto", choices=kernels.MODES,
                        help="compiled backends where they apply (auto) or PyTorch only (torch)")
    parser.add_argument("--data", type=Path, default=DATA,
                        help="photo folder with freiburg/ (default: data/ in the repository root)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    kernels.set_mode(args.kernels)
    thr = args.thr if args.thr is not None else (-1e4 if args.opt else 0.0)
    torch.manual_seed(0)  # the same random weights in every run
    matcher = load_vmatcher(args.variant, args.weights, device="cpu", precision=args.precision, opt=args.opt,
                            thr=thr)
    rows = []
    for size in args.sizes:
        width, height = map(int, size.split("x"))
        rows.append((size, profile_forward(matcher, *load_pair(width, height, args.data), runs=args.runs)))
    columns = list(STAGES) + ["other", "total"]
    mode = "Opt" if args.opt else "full"
    print(f"VMatcher-{matcher.variant} {mode} {args.precision}, {torch.get_num_threads()} threads, ms per pair "
          f"(selective_scan is part of mamba_v/mamba_v_s; weights: {matcher.weights}; thr {thr}; "
          f"kernels {kernels.mode()}; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}; load average {os.getloadavg()[0]:.1f})")
    print("| size | matches | " + " | ".join(columns) + " |")
    print("|" + "---|" * (len(columns) + 2))
    for size, r in rows:
        print(f"| {size} | {int(r['matches'])} | " + " | ".join(f"{r[c]:.0f}" for c in columns) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Winograd F(4x4, 3x3) against oneDNN's direct convolution on the model's stride-1 3x3 convs (fp32, NHWC, CPU).

For each conv of VMatcher's backbone and fine preprocessing (input / output channels and the resolution it
runs at) and each image size: the median time of ``common.winograd_conv3x3`` and of the fused oneDNN
conv + ReLU (the path it replaces), and the largest error of each against the float64 convolution,
relative to the output's largest magnitude. ``WINOGRAD_MIN_CHANNELS`` in ``model/common.py`` comes from
this table: convs with 64 inputs are transform-bound; they lost on AVX-512 and gain on AVX2 (Zen 3), so the
threshold is 64 on AVX2 CPUs and 128 elsewhere (the script times every conv anyway).

``--pairs DIR`` adds the whole forward (shipped VMatcher-T, Opt, fp32) on the TUM pair at 640x480 and the
Sceaux pair at 1024x768 of ``bench_matchers.py`` for each ``--min-channels`` threshold (``off``: oneDNN only),
the thresholds interleaved in every round, since the single-conv times of the 128-channel convs vary between
runs by more than their gain.

    MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=17179869184 \
        python benchmarks/bench_winograd.py [--sizes 640x480 1024x768] [--runs 5] [--threads 2] \
        [--pairs ../shared/data --min-channels off 128 256]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mapping import cpu_name  # noqa: E402
from vmatcher_hloc.model import common  # noqa: E402

#: (label, input channels, output channels, downsampling of the image) of the stride-1 3x3 convs
CONVS = [("backbone block_2/3", 64, 64, 2), ("backbone block_5/6", 128, 128, 4),
         ("backbone block_8/9", 256, 256, 8), ("fine layer2_outconv2[0]", 256, 256, 4),
         ("fine layer2_outconv2[3]", 256, 128, 4), ("fine layer1_outconv2[0]", 128, 128, 2),
         ("fine layer1_outconv2[3]", 128, 64, 2)]


def median_seconds(fn: Callable[[], object], runs: int) -> float:
    fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=["640x480", "1024x768"], help="image sizes WxH")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--pairs", type=Path, default=None,
                        help="photo folder with freiburg/ and sceaux_castle/: also time the whole forward")
    parser.add_argument("--min-channels", nargs="+", default=["off", "128", "256"],
                        help="WINOGRAD_MIN_CHANNELS values for --pairs (off: never)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    common.WINOGRAD_MIN_CHANNELS = 1  # time every conv, also those the threshold leaves to oneDNN
    print(f"{cpu_name()}, torch {torch.__version__}, {args.threads} threads, median of {args.runs}\n")
    print("| size | conv | in -> out | map | oneDNN ms | Winograd ms | speed-up | error oneDNN | error Winograd |")
    print("|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        width, height = (int(v) for v in size.split("x"))
        for label, cin, cout, down in CONVS:
            conv = nn.Conv2d(cin, cout, 3, 1, 1).eval()
            x = torch.rand(1, cin, height // down, width // down).contiguous(memory_format=torch.channels_last)
            with torch.no_grad():
                ref = F.relu(F.conv2d(x.double(), conv.weight.double(), conv.bias.double(), padding=1))

                def direct() -> torch.Tensor:
                    return torch.ops.mkldnn._convolution_pointwise(x, conv.weight, conv.bias, [1, 1], [1, 1],
                                                                   [1, 1], 1, "relu", [], "")

                def winograd() -> torch.Tensor:
                    out = common.winograd_conv3x3(conv, x, "relu")
                    if out is None:
                        raise SystemExit("the winograd backend does not apply here (numba missing?)")
                    return out

                errors = [float((fn().double() - ref).abs().max() / ref.abs().max()) for fn in (direct, winograd)]
                t_direct, t_wino = median_seconds(direct, args.runs), median_seconds(winograd, args.runs)
            print(f"| {size} | {label} | {cin} -> {cout} | {x.shape[3]}x{x.shape[2]} | {t_direct * 1e3:.0f} | "
                  f"{t_wino * 1e3:.0f} | {t_direct / t_wino:.2f}x | {errors[0]:.1e} | {errors[1]:.1e} |", flush=True)
    if args.pairs is not None:
        time_forward(args.pairs, args.min_channels, args.runs)


def time_forward(photos: Path, thresholds: list[str], runs: int) -> None:
    """Median forward seconds of T Opt fp32 on the benchmark pairs per ``WINOGRAD_MIN_CHANNELS`` value."""
    from vmatcher_hloc import load_model

    tum, sceaux = photos / "freiburg", photos / "sceaux_castle"
    pairs = {"640x480": (tum / "1341847980.722988.png", tum / "1341847983.738736.png", 640),
             "1024x768": (sceaux / "100_7100.jpg", sceaux / "100_7101.jpg", 1024)}
    matcher = load_model("vmatcher-t", weights="shipped", device="cpu", precision="fp32", opt=True)
    values = {t: (10 ** 9 if t == "off" else int(t)) for t in thresholds}
    print(f"\n| pair | {' | '.join(f'min channels {t}, s' for t in thresholds)} | matches |")
    print(f"|---|{'---|' * len(thresholds)}---|")
    for size, (a, b, side) in pairs.items():
        times: dict[str, list[float]] = {t: [] for t in thresholds}
        counts = set()
        for round_ in range(runs + 1):  # the first round warms up
            for t in thresholds:
                common.WINOGRAD_MIN_CHANNELS = values[t]
                result = matcher.match(a, b, resize_max=side)
                counts.add(len(result["scores"]))
                if round_:
                    times[t].append(result["time"])
        print(f"| {size} | {' | '.join(f'{statistics.median(times[t]):.2f}' for t in thresholds)} | "
              f"{'/'.join(map(str, sorted(counts)))} |", flush=True)


if __name__ == "__main__":
    main()

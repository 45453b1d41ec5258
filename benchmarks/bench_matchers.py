"""VMatcher T/B x full/Opt x fp32/bf16 against LoFTR (kornia) and ELoFTR (efficientloftr-inference) on the CPU.

Every configuration runs in its own worker process (so that its peak RSS is its own); the parent sends
"run once" to the workers in turn, so the configurations are timed interleaved under the same machine
load. Per configuration: ``--warmup`` untimed runs, then ``--runs`` timed runs (median and min reported),
the number of matches and the worker's peak RSS (``ru_maxrss``: imports + model + the largest forward).

All models get the same grayscale pair: two TUM frames (``DIR/freiburg``) at 640x480, two Sceaux castle photos
(``DIR/sceaux_castle``) at larger sizes, from the photo folder ``--data DIR`` (default: data/ in the repository
root), or scikit-image photos when those are absent.
LoFTR and ELoFTR have RANDOM weights (no peer weights can be downloaded here); VMatcher uses ``--weights``
(``shipped``, ``random``, ``official`` or a checkpoint path), by default the weights shipped with the package
for VMatcher-T and seeded random weights for the variants that ship none (VMatcher-B). Random weights do not change the work of the networks, but they do change the number of matches, so every
randomly initialised matcher's coarse threshold is lowered to keep every mutual nearest neighbour (the
most fine-stage work). The commands of docs/BENCHMARKS.md:

    MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=17179869184 \\
        python benchmarks/bench_matchers.py --size 640x480 --runs 5
    python benchmarks/bench_matchers.py --size 1184x888 --runs 3 --configs vmatcher-t-opt-bf16 vmatcher-b-opt-bf16
    python benchmarks/bench_matchers.py --fidelity --weights vmatcher_hloc/weights/vmatcher-t_homography.pt

Before/after timings of two checkouts in one run, interleaved: a VMatcher configuration with ``@<checkout>``
(``--configs vmatcher-t-opt-fp32@/tmp/before vmatcher-t-opt-fp32``) imports vmatcher_hloc from that checkout
in its worker (``PYTHONPATH=<checkout>`` does so for every worker); the VMatcher workers speak both the current
API (``load_model(variant, weights)``) and the older one (``load_model(name, weights=None)``, None meaning
shipped, else random), see ``load_vmatcher``.

On a GPU (fp16 autocast; mamba_ssm's kernels when installed), 640x480 and 1184 px:

    python benchmarks/bench_matchers.py --device cuda --runs 10 --warmup 3
    python benchmarks/bench_matchers.py --device cuda --size 1184x888 --runs 10 --warmup 3
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import multiprocessing as mp
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

# Two OpenMP runtimes share this process (torch's and the one numba's scan kernel uses); with their default
# spin-waiting, idle workers of one starve the other on a small CPU. Passive waiting must be chosen before torch
# is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"  # default photo folder (--data)
PAIRS = {  # (folder inside the photo folder, two files) per aspect ratio
    "freiburg": ("freiburg", ("1341847980.722988.png", "1341847983.738736.png")),
    "sceaux": ("sceaux_castle", ("100_7100.jpg", "100_7101.jpg")),
}
VMATCHER = [f"vmatcher-{m}-{mode}-{p}" for m in ("t", "b") for mode in ("full", "opt") for p in ("fp32", "bf16")]
PEERS = ["loftr-fp32", "loftr-bf16", "eloftr-fp32", "eloftr-bf16"]
# --device cuda: fp16 autocast, T/B x full/Opt against ELoFTR
GPU_CONFIGS = ([f"vmatcher-{m}-{mode}-fp16" for m in ("t", "b") for mode in ("full", "opt")]
               + ["vmatcher-t-opt-fp32", "eloftr-fp32", "eloftr-fp16", "loftr-fp16"])
DTYPES = {"fp32": None, "bf16": "bfloat16", "fp16": "float16"}


def load_pair(width: int, height: int, pair: str,
              data: str | os.PathLike = DATA) -> tuple[np.ndarray, np.ndarray, str]:
    """Two real grayscale frames (``PAIRS[pair]`` inside the photo folder ``data``, else a scikit-image photo and
    a shifted crop) resized to width x height, float32 in [0, 1], and a description of the source."""
    import cv2

    folder, names = PAIRS[pair]
    paths = [Path(data) / folder / n for n in names]
    if all(p.exists() for p in paths):
        images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
        source = f"{folder}/{names[0]}, {names[1]}"
    else:
        from skimage import color, data

        rgb = data.astronaut()
        images = [(color.rgb2gray(rgb) * 255).astype(np.uint8),
                  (color.rgb2gray(rgb[16:, 24:]) * 255).astype(np.uint8)]
        source = "scikit-image astronaut (crop-shifted pair)"
    out = [cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
           for img in images]
    return out[0], out[1], source


WEIGHTS_HELP = ("VMatcher weights: shipped (the file inside the package), random, official (download) or a "
                "checkpoint path (default: shipped for VMatcher-T, random for the variants without a shipped "
                "file, e.g. B)")


def vmatcher_api() -> str:
    """Which ``vmatcher_hloc`` is imported: "new" (``load_model(variant, weights="official"|"shipped"|"random"|
    path)``) or "old" (``load_model(name, weights=None)``, None meaning the shipped file, else random)."""
    from vmatcher_hloc import load_model

    return "new" if next(iter(inspect.signature(load_model).parameters)) == "variant" else "old"


def variant_name(variant: str) -> str:
    """"T", "t" or "vmatcher-t" -> "T" (the registry's spelling under the new API)."""
    if vmatcher_api() == "new":
        from vmatcher_hloc.registry import get_model

        return get_model(variant).variant
    key = str(variant).strip().lower()
    return (key[len("vmatcher-"):] if key.startswith("vmatcher-") else key).upper().replace("BI", "Bi")


def weights_choice(variant: str, weights: str | os.PathLike | None) -> str | os.PathLike:
    """``weights``, or when None the default: "shipped" where the variant has a shipped file, else "random"."""
    if weights is not None:
        return weights
    if vmatcher_api() == "new":
        from vmatcher_hloc.registry import get_model

        return "shipped" if get_model(variant).shipped is not None else "random"
    from vmatcher_hloc.weights import shipped_weights

    return "shipped" if shipped_weights(f"vmatcher-{variant_name(variant).lower()}") is not None else "random"


def load_vmatcher(variant: str, weights: str | os.PathLike | None = None, **kwargs):
    """``load_model`` of whichever API is imported (:func:`vmatcher_api`) with the weights of
    :func:`weights_choice`; ``kwargs`` (device, precision, opt, overrides) pass through."""
    from vmatcher_hloc import load_model

    variant, weights = variant_name(variant), weights_choice(variant, weights)
    if vmatcher_api() == "new":
        return load_model(variant, weights=weights, **kwargs)
    name = f"vmatcher-{variant.lower()}"
    if str(weights).lower() == "random":  # the old API's random init is weights=None where nothing is shipped
        from vmatcher_hloc.weights import shipped_weights

        if shipped_weights(name) is not None:
            raise ValueError(f"the old API (this vmatcher_hloc) cannot load random weights for {name}: it ships "
                             "weights")
        weights = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its random-weights warning
        return load_model(name, weights=weights, **kwargs)


def matcher_label(matcher) -> str:
    """VMatcher-<variant> with its weights (the old API's Matcher has ``name`` where the new one has ``variant``)."""
    variant = getattr(matcher, "variant", None) or variant_name(matcher.name)
    return f"VMatcher-{variant}, weights={matcher.weights}"


def package_label() -> str:
    import vmatcher_hloc

    return f"vmatcher_hloc from {Path(vmatcher_hloc.__file__).parent} ({vmatcher_api()} API)"


def build(config: str, weights: str | None, device: str = "cpu"):
    """-> (callable(image0, image1) -> number of matches, description); inputs live on ``device``."""
    import torch

    torch.manual_seed(0)  # the same random weights in every run
    family, *rest = config.split("-")
    precision = rest[-1]
    if family == "vmatcher":
        size, mode = rest[0], rest[1]
        opt = mode == "opt"
        trained = str(weights_choice(size, weights)).lower() != "random"  # shipped, official or a path
        thr = None if trained else (-1e4 if opt else 0.0)  # random weights: every mutual NN
        overrides = {} if thr is None else {"thr": thr}
        matcher = load_vmatcher(size, weights, device=device, precision=precision, opt=opt, **overrides)

        def run(a, b):
            return len(matcher.match_tensors(a, b)["scores"])

        return run, f"{matcher_label(matcher)}, thr={'default' if thr is None else thr}, {package_label()}"

    dtype = getattr(torch, DTYPES[precision]) if DTYPES[precision] else None
    autocast = torch.autocast(device, dtype=dtype or torch.float32, enabled=dtype is not None)
    fmt = torch.channels_last if precision == "bf16" and device == "cpu" else torch.contiguous_format
    if family == "loftr":
        import copy

        from kornia.feature import LoFTR
        from kornia.feature.loftr.loftr import default_cfg

        cfg = copy.deepcopy(default_cfg)
        cfg["match_coarse"]["thr"] = 0.0
        net = LoFTR(pretrained=None, config=cfg).eval().to(device, memory_format=fmt)

        def run(a, b):
            with torch.inference_mode(), autocast:
                out = net({"image0": a.contiguous(memory_format=fmt), "image1": b.contiguous(memory_format=fmt)})
            return len(out["keypoints0"])

        return run, "kornia LoFTR (outdoor config), random weights, coarse thr 0"
    if family == "eloftr":
        # ELoFTR's own code (the efficientloftr-inference package), RepVGG and the fine convs reparameterized
        # as its inference path does; full config (dual softmax)
        from efficientloftr_inference import LoFTR as ELoFTR, full_config, reparameter

        net = reparameter(ELoFTR(config=full_config(coarse_threshold=0.0, npe_long_side=832)).eval())
        net = net.to(device, memory_format=fmt)

        def run(a, b):
            data = {"image0": a.contiguous(memory_format=fmt), "image1": b.contiguous(memory_format=fmt)}
            with torch.inference_mode(), autocast:
                net(data)
            return len(data["mkpts0_f"])

        return run, "efficientloftr-inference ELoFTR (full config, reparameterized), random weights, coarse thr 0"
    raise ValueError(f"unknown configuration {config!r}")


def worker(conn, config: str, weights: str | None, threads: int, image0, image1, device: str = "cpu") -> None:
    """Build ``config``; then on "run" match the pair once and answer (seconds, matches), on "stop" answer
    the peak RSS in MB (on CUDA: the peak of allocated GPU memory). Failures are answered as ("error", message)."""
    config, _, checkout = config.partition("@")
    if checkout:  # this worker times the package of another checkout
        sys.path.insert(0, str(Path(checkout).resolve()))
    import torch

    torch.set_num_threads(threads)
    cuda = device.startswith("cuda")

    def peak_mb() -> float:
        if cuda:
            return torch.cuda.max_memory_allocated() / 2**20
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    try:
        run, desc = build(config, weights, device)
        a, b = (torch.from_numpy(x)[None, None].to(device) for x in (image0, image1))
    except Exception as err:  # noqa: BLE001 (reported by the parent)
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", desc, peak_mb()))
    while True:
        if conn.recv() == "stop":
            conn.send(peak_mb())
            return
        try:
            if cuda:
                torch.cuda.synchronize()
            start = time.perf_counter()
            n = run(a, b)
            if cuda:
                torch.cuda.synchronize()
            conn.send((time.perf_counter() - start, n))
        except Exception as err:  # noqa: BLE001
            conn.send(("error", f"{type(err).__name__}: {str(err).splitlines()[0]}"))


def fidelity(weights: str | None, image0, image1, source: str, threads: int) -> int:
    """Share of the fp32 matches that bf16 reproduces within 1 px (both ends), same weights and pair."""
    import torch

    torch.set_num_threads(threads)
    a, b = (torch.from_numpy(x)[None, None] for x in (image0, image1))
    label = None
    for name, opt, overrides in (("full", False, {}), ("Opt", True, {}),
                                 ("Opt, similarity in fp32 (fp16matmul=False)", True, {"fp16matmul": False})):
        out = {}
        for precision in ("fp32", "bf16"):
            torch.manual_seed(0)
            matcher = load_vmatcher("T", weights, device="cpu", precision=precision, opt=opt, **overrides)
            if label is None:
                label = matcher_label(matcher)
                print(f"# {label}, {source} at {tuple(a.shape[-2:])} (H, W); {package_label()}")
                print("| mode | fp32 matches | bf16 matches | fp32 matches reproduced within 1 px |")
                print("|---|---|---|---|")
            out[precision] = matcher.match_tensors(a, b)
        k0, k1 = out["fp32"]["keypoints0"], out["fp32"]["keypoints1"]
        b0, b1 = out["bf16"]["keypoints0"], out["bf16"]["keypoints1"]
        if len(k0) and len(b0):
            near = ((torch.cdist(k0, b0) <= 1) & (torch.cdist(k1, b1) <= 1)).any(1).float().mean().item()
        else:
            near = float("nan")
        print(f"| {name} | {len(k0)} | {len(b0)} | {near:.1%} |")
    return 0


def machine(device: str = "cpu") -> str:
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        model = next(line.split(":", 1)[1].strip() for line in lscpu.splitlines() if line.startswith("Model name"))
        flags = next(line for line in lscpu.splitlines() if line.startswith("Flags"))
        amx = "AMX-bf16" if "amx_bf16" in flags else "no AMX"
    except (OSError, StopIteration):
        model, amx = platform.processor(), "?"
    import torch

    from vmatcher_hloc.precision import cpu_has_fast_bf16

    native = "native bf16" if cpu_has_fast_bf16() else "no native bf16: the bf16 rows are emulated by oneDNN"
    gpu = f"GPU {torch.cuda.get_device_name(device)}, CUDA {torch.version.cuda}, " if device.startswith("cuda") else ""
    return (f"{gpu}{model}, {os.cpu_count()} cores, {amx}, {native}, torch {torch.__version__}, "
            f"load average before the run {os.getloadavg()[0]:.2f}; {package_label()}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="640x480", help="WxH of both images")
    parser.add_argument("--configs", nargs="+", default=None,
                        help=f"from {VMATCHER + PEERS} (CPU default: all), or with --device cuda {GPU_CONFIGS} "
                             "(the default there)")
    parser.add_argument("--device", default="cpu", help="cpu, or cuda (times after torch.cuda.synchronize(); "
                        "memory is the peak of allocated GPU memory)")
    parser.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--data", type=Path, default=DATA,
                        help="photo folder with freiburg/ and sceaux_castle/ (default: data/ in the repository root)")
    parser.add_argument("--fidelity", action="store_true",
                        help="instead of timing: how many fp32 matches of VMatcher-T bf16 reproduces (--weights; "
                             "default shipped)")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            parser.error(f"--device {args.device}: this torch ({torch.__version__}) sees no CUDA device")
    if args.configs is None:
        args.configs = GPU_CONFIGS if args.device.startswith("cuda") else VMATCHER + PEERS
    width, height = map(int, args.size.split("x"))
    pair = "freiburg" if width <= 640 else "sceaux"  # the TUM frames are 640x480: no upsampling
    image0, image1, source = load_pair(width, height, pair, args.data)
    if args.fidelity:
        return fidelity(args.weights, image0, image1, source, args.threads)
    ctx = mp.get_context("spawn")
    workers, desc, base_rss = {}, {}, {}
    print(f"# {machine(args.device)}")
    print(f"# images: {source} at {width}x{height}; {args.threads} threads; warm-up {args.warmup}, "
          f"{args.runs} timed runs, interleaved")
    for config in args.configs:  # start one at a time (model builds would disturb each other's timing)
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=worker, args=(child, config, args.weights, args.threads, image0, image1,
                                                args.device))
        proc.start()
        answer = parent.recv()
        if answer[0] == "error":
            print(f"# {config}: cannot build: {answer[1]}")
            proc.join()
            continue
        _, desc[config], base_rss[config] = answer
        workers[config] = (proc, parent)
    times: dict[str, list[float]] = {c: [] for c in workers}
    matches: dict[str, int] = {}
    for round_ in range(args.warmup + args.runs):
        for config, (_, conn) in workers.items():
            if config in matches and matches[config] == "error":
                continue
            conn.send("run")
            answer = conn.recv()
            if answer[0] == "error":
                print(f"# {config}: failed: {answer[1]}")
                matches[config] = "error"
                continue
            seconds, matches[config] = answer
            if round_ >= args.warmup:
                times[config].append(seconds)
    rss = {}
    for config, (proc, conn) in workers.items():
        conn.send("stop")
        rss[config] = conn.recv()
        proc.join()
    print(f"# load average after the run {os.getloadavg()[0]:.2f}")
    memory = "peak GPU MB allocated" if args.device.startswith("cuda") else "peak RSS MB"
    print_table([c for c in workers if times[c]], times, matches, rss, base_rss, desc, memory)
    return 0


def print_table(configs, times, matches, rss, base_rss, desc, memory: str = "peak RSS MB") -> None:
    med = {c: statistics.median(times[c]) for c in configs}
    print(f"| configuration | median s | min s | matches | {memory} (after build) |")
    print("|---|---|---|---|---|")
    for c in configs:
        print(f"| {c} | {med[c]:.3f} | {min(times[c]):.3f} | {matches[c]} | {rss[c]:.0f} ({base_rss[c]:.0f}) |")
    peers = [p for p in PEERS + GPU_CONFIGS if p in med and not p.startswith("vmatcher")]
    peers = list(dict.fromkeys(peers))
    ours = [c for c in configs if c.startswith("vmatcher")]
    if peers and ours:
        print()
        print("speed-up of each VMatcher configuration (median peer time / median VMatcher time):")
        print("| configuration | " + " | ".join(f"vs {p}" for p in peers) + " |")
        print("|---|" + "---|" * len(peers))
        for c in ours:
            print(f"| {c} | " + " | ".join(f"{med[p] / med[c]:.1f}x" for p in peers) + " |")
    for c in configs:
        print(f"# {c}: {desc[c]}")


if __name__ == "__main__":
    if importlib.util.find_spec("vmatcher_hloc") is None:  # not installed: this checkout's (PYTHONPATH wins)
        sys.path.insert(0, str(ROOT))
    raise SystemExit(main())

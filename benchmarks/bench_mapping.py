"""Mapping an image folder: ``vmatcher-hloc map`` against pycolmap's own SIFT pipeline, on the same images.

Per scene: registered / total images, 3-D points, mean track length, mean reprojection error and seconds per
stage, for pycolmap (``extract_features`` + ``match_exhaustive`` + ``incremental_mapping``, default options)
and for VMatcher (exhaustive pairs, dense matching at ``--resize-max``, the same incremental mapper).

    python benchmarks/bench_mapping.py --scenes data/sacre_coeur/mapping data/sceaux_castle \\
        --variant T --weights shipped --resize-max 1024 --outputs outputs/bench_mapping
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import time
from pathlib import Path

from vmatcher_hloc.images import list_images
from vmatcher_hloc.sfm.mapping import map_images
from vmatcher_hloc.sfm.summary import summarize


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        name = next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
        flags = " ".join(sorted({f for f in ("amx_bf16", "avx512_bf16") if f in out}))
        return f"{name} ({flags or 'no native bf16'})"
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown CPU"


def sift_pipeline(image_dir: Path, names: list[str], out: Path) -> dict:
    """pycolmap's SIFT SfM with default options; returns the model's summary and seconds per stage."""
    import pycolmap

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    database = out / "database.db"
    seconds = {}
    t = time.perf_counter()
    pycolmap.extract_features(database, image_dir, image_names=names)
    seconds["features"] = time.perf_counter() - t
    t = time.perf_counter()
    pycolmap.match_exhaustive(database)
    seconds["matching"] = time.perf_counter() - t
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(database, image_dir, out / "models")
    seconds["mapping"] = time.perf_counter() - t
    if not models:
        return {"model": None, "seconds": seconds, "num_input_images": len(names)}
    best = max(models.values(), key=lambda r: r.num_reg_images())
    return {"model": str(out), **summarize(best, len(names)), "seconds": seconds}


def row(method: str, scene: str, s: dict) -> str:
    secs = " + ".join(f"{k} {v:.0f}" for k, v in s["seconds"].items())
    total = sum(s["seconds"].values())
    if s.get("model") is None:
        return f"| {scene} | {method} | 0 / {s['num_input_images']} | - | - | - | {total:.0f} s ({secs}) |"
    return (f"| {scene} | {method} | {s['num_reg_images']} / {s['num_input_images']} | {s['num_points3D']} | "
            f"{s['mean_track_length']:.2f} | {s['mean_reprojection_error']:.2f} | {total:.0f} s ({secs}) |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=Path, nargs="+", required=True, help="image folders, one per scene")
    parser.add_argument("--outputs", type=Path, default=Path("outputs/bench_mapping"))
    parser.add_argument("--variant", default="T")
    parser.add_argument("--weights", default="shipped", help="official, shipped or a checkpoint path")
    parser.add_argument("--resize-max", type=int, default=1024)
    parser.add_argument("--conf", default="vmatcher_mapping",
                        help="hloc-style conf (default: the one `vmatcher-hloc map` uses)")
    parser.add_argument("--skip-sift", action="store_true")
    args = parser.parse_args()
    rows, results = [], {}
    for scene in args.scenes:
        names, _ = list_images(scene)
        key = scene.name if scene.name != "mapping" else scene.parent.name
        out = args.outputs / key
        results[key] = {}
        if not args.skip_sift:
            results[key]["sift"] = sift_pipeline(scene, names, out / "sift")
            rows.append(row("pycolmap SIFT", key, results[key]["sift"]))
        results[key]["vmatcher"] = map_images(scene, out / "vmatcher", conf=args.conf, variant=args.variant,
                                              weights=args.weights, resize_max=args.resize_max)
        rows.append(row(f"VMatcher-{args.variant} ({args.weights})", key, results[key]["vmatcher"]))
        print(rows[-1], flush=True)
    print(f"\n{cpu_name()}, resize_max {args.resize_max}, conf {args.conf}\n")
    print("| scene | method | registered | points | track length | reproj. px | time (s per stage) |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    args.outputs.mkdir(parents=True, exist_ok=True)
    (args.outputs / "results.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()

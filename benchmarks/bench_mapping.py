"""Mapping an image folder: ``vmatcher-hloc map`` against pycolmap's own SIFT pipeline, on the same images.

Per scene: registered / total images, 3-D points, mean track length, mean reprojection error and seconds per
stage, for pycolmap (``extract_features`` + ``match_exhaustive`` + ``incremental_mapping``, default options)
and for VMatcher (exhaustive pairs, dense matching at ``--resize-max``, the same incremental mapper).

    python benchmarks/bench_mapping.py --scenes data/sacre_coeur/mapping data/sceaux_castle \\
        --variant T --weights shipped --resize-max 1024 --outputs outputs/bench_mapping

COLMAP's incremental mapper is not repeatable with several threads: on the same matches the point count of
sacre_coeur has differed several-fold between runs. ``--repeats N`` reruns the mapping stage N times on the
same matches (VMatcher's dense matching and SIFT's features and matches are computed once) and prints every
run and the median, so two weights files are compared on medians, not on one draw. "suspect" counts the
registered images whose intrinsics are implausible by COLMAP's own limits or that observe no 3-D point.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import statistics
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


def sift_pipeline(image_dir: Path, names: list[str], out: Path, repeats: int = 1) -> list[dict]:
    """pycolmap's SIFT SfM with default options, the mapping stage run ``repeats`` times on the same
    database; per run, the model's summary and seconds per stage (features and matching: the first run's)."""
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
    runs = []
    for run in range(repeats):
        models_dir = out / f"models_{run}"
        t = time.perf_counter()
        models = pycolmap.incremental_mapping(database, image_dir, models_dir)
        run_seconds = {**seconds, "mapping": time.perf_counter() - t}
        if not models:
            runs.append({"model": None, "seconds": run_seconds, "num_input_images": len(names)})
            continue
        best = max(models.values(), key=lambda r: r.num_reg_images())
        runs.append({"model": str(models_dir), **summarize(best, len(names)), "seconds": run_seconds})
    return runs


def spread(method: str, scene: str, runs: list[dict]) -> str:
    """One line: the median, least and most points over the runs, and how many registered every image."""
    points = sorted(r.get("num_points3D", 0) if r.get("model") else 0 for r in runs)
    complete = sum(1 for r in runs if r.get("model") and r["num_reg_images"] == r["num_input_images"])
    suspect = sum(1 for r in runs if r.get("suspect_images"))
    return (f"{scene}, {method}: {len(runs)} runs, points median {statistics.median(points):.0f} "
            f"(min {points[0]}, max {points[-1]}), all images registered in {complete} / {len(runs)}, "
            f"with suspect images (implausible intrinsics or no points) in {suspect} / {len(runs)}")


def row(method: str, scene: str, s: dict) -> str:
    secs = " + ".join(f"{k} {v:.0f}" for k, v in s["seconds"].items())
    total = sum(s["seconds"].values())
    if s.get("model") is None:
        return f"| {scene} | {method} | 0 / {s['num_input_images']} | - | - | - | {total:.0f} s ({secs}) |"
    suspect = f" ({len(s['suspect_images'])} suspect)" if s.get("suspect_images") else ""
    return (f"| {scene} | {method} | {s['num_reg_images']} / {s['num_input_images']}{suspect} | {s['num_points3D']} | "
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
    parser.add_argument("--repeats", type=int, default=1,
                        help="mapping runs per method on the same matches (the mapper varies run to run)")
    parser.add_argument("--no-camera-repair", action="store_true",
                        help="map as hloc does, keeping cameras whose bundle adjustment diverged")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    rows, spreads, results = [], [], {}
    for scene in args.scenes:
        names, _ = list_images(scene)
        key = scene.name if scene.name != "mapping" else scene.parent.name
        out = args.outputs / key
        results[key] = {}
        methods = {}
        if not args.skip_sift:
            methods["pycolmap SIFT"] = results[key]["sift"] = sift_pipeline(scene, names, out / "sift", args.repeats)
            rows.extend(row("pycolmap SIFT", key, r) for r in methods["pycolmap SIFT"])
            print("\n".join(rows[-args.repeats:]), flush=True)
        name = f"VMatcher-{args.variant} ({args.weights}{', no camera repair' if args.no_camera_repair else ''})"
        methods[name] = results[key]["vmatcher"] = []
        for _ in range(args.repeats):  # reruns reuse the dense matches in the HDF5 files
            methods[name].append(map_images(scene, out / "vmatcher", conf=args.conf, variant=args.variant,
                                            weights=args.weights, resize_max=args.resize_max,
                                            repair_cameras=not args.no_camera_repair))
            rows.append(row(name, key, methods[name][-1]))
            print(rows[-1], flush=True)
        if args.repeats > 1:
            spreads.extend(spread(method, key, runs) for method, runs in methods.items())
    print(f"\n{cpu_name()}, resize_max {args.resize_max}, conf {args.conf}\n")
    print("| scene | method | registered | points | track length | reproj. px | time (s per stage) |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    if spreads:
        print("\n" + "\n".join(spreads))
    args.outputs.mkdir(parents=True, exist_ok=True)
    (args.outputs / "results.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()

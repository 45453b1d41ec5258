"""An image folder -> a COLMAP model in one call: pairs, dense matching, database, verification, mapping.

``map_images(image_dir, outputs, ...)`` is what ``vmatcher-hloc map`` runs. Outputs (``outputs/``):
``pairs-*.txt``, the hloc features and matches HDF5 files, and ``sfm/`` with the largest model (pycolmap's
binary files), ``database.db``, the other models under ``models/<i>`` and ``summary.json``. Rerunning after an
interruption reuses the finished matching (the dense pass resumes from its staging folder).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any, Sequence

from ..errors import VMatcherError
from ..images import list_images
from ..matching import get_conf
from ..matching import main as match_dense
from ..matching.executors import Executor
from ..registry import DEFAULT_WEIGHTS
from .reconstruction import DEFAULT_MAPPER_TRIALS, main as reconstruct
from .summary import MAX_EXTRA_PARAM, MAX_FOCAL_LENGTH_RATIO, MIN_FOCAL_LENGTH_RATIO, summarize

logger = logging.getLogger(__name__)

#: below this many images exhaustive pairs are cheap enough to be the default
EXHAUSTIVE_MAX_IMAGES = 50


class MappingError(VMatcherError):
    """The input cannot be mapped (no or one image, unusable pairs spec)."""


def _pairs_spec(spec: str | Path | None, num_images: int) -> tuple[str, int | None]:
    """``"exhaustive"``, ``"sequential:N"``, ``"retrieval:K"`` or a pairs file -> (kind, number)."""
    if spec is None:
        return ("exhaustive", None) if num_images <= EXHAUSTIVE_MAX_IMAGES else ("retrieval", 20)
    text = str(spec)
    kind, _, number = text.partition(":")
    if kind in ("exhaustive", "sequential", "retrieval"):
        if kind == "exhaustive":
            if number:
                raise MappingError(f"pairs spec {text!r}: 'exhaustive' takes no number")
            return kind, None
        if not number.isdigit() or int(number) < 1:
            raise MappingError(f"pairs spec {text!r}: write {kind}:N with N >= 1")
        return kind, int(number)
    if not Path(text).is_file():
        raise MappingError(f"pairs spec {text!r}: not exhaustive, sequential:N, retrieval:K or an existing file")
    return "file", None


def make_pairs(spec: str | Path | None, names: list[str], image_dir: Path, outputs: Path, conf: dict[str, Any],
               descriptors: Path | None = None) -> Path:
    """Write the pairs file for ``spec`` over ``names`` and return its path."""
    from .. import pairs as P

    kind, number = _pairs_spec(spec, len(names))
    if kind == "file":
        return Path(spec)
    if kind == "exhaustive":
        path = outputs / "pairs-exhaustive.txt"
        P.pairs_from_exhaustive(path, image_list=names)
    elif kind == "sequential":
        path = outputs / f"pairs-sequential{number}.txt"
        P.pairs_from_sequential(path, image_list=names, window=number)
    else:
        from ..retrieval import compute_global_descriptors, pairs_from_global

        if descriptors is None:
            descriptors = outputs / "global-descriptors-vmatcher.h5"
            model = conf["model"]
            compute_global_descriptors(_retrieval_matcher(model), image_dir, names, descriptors)
        path = outputs / f"pairs-retrieval{number}.txt"
        pairs_from_global(descriptors, path, number, names=names)
    return path


def _retrieval_matcher(model_conf: dict[str, Any]):
    from ..api import load_model

    return load_model(model_conf.get("variant"), model_conf.get("weights", DEFAULT_WEIGHTS),
                      device=model_conf.get("device", "auto"), precision=model_conf.get("precision", "auto"))


def _model_sizes(sfm_dir: Path, largest) -> list[dict[str, Any]]:
    """Every model found, largest first: the one moved into ``sfm_dir`` and the others under ``models/<i>``."""
    import pycolmap

    sizes = [] if largest is None else [{"model": str(sfm_dir), "registered_images": int(largest.num_reg_images()),
                                         "points3D": int(largest.num_points3D())}]
    models = sfm_dir / "models"
    for path in sorted(models.iterdir(), key=lambda p: int(p.name) if p.name.isdigit() else 1 << 30) \
            if models.is_dir() else []:
        if (path / "images.bin").exists():
            rec = pycolmap.Reconstruction(str(path))
            sizes.append({"model": str(path), "registered_images": int(rec.num_reg_images()),
                          "points3D": int(rec.num_points3D())})
    return sizes[:1] + sorted(sizes[1:], key=lambda m: -m["registered_images"])


def map_images(image_dir: str | Path, outputs: str | Path, pairs: str | Path | None = None,
               conf: str | dict[str, Any] = "vmatcher_mapping", variant: str | None = None, weights: str | None = None,
               mapper: str = "incremental", camera_mode: str = "auto", camera_model: str | None = None,
               camera_params: str | None = None, max_kps: int | None = 8192, resize_max: int | None = None,
               descriptors: str | Path | None = None, viz: bool = False,
               mapper_options: dict[str, Any] | None = None, mapper_trials: int = DEFAULT_MAPPER_TRIALS,
               rotations: Sequence[float] | None = None, repair_cameras: bool = True,
               executor: Executor | str | None = None) -> dict[str, Any]:
    """Map the images below ``image_dir``; returns the summary (also written to ``outputs/sfm/summary.json``).

    ``pairs``: ``"exhaustive"`` (default below 50 images), ``"sequential:N"``, ``"retrieval:K"`` (global
    descriptors from ``descriptors``, an hloc file, else computed from the network's own features) or a pairs
    file. ``conf`` names a dense conf (default ``vmatcher_mapping``) or is one; ``variant`` / ``weights`` / ``resize_max`` /
    ``rotations`` (the rotation search of ``conf["model"]``, e.g. ``[0, 90, 180, 270]``: one forward per angle)
    override it. Intrinsics: EXIF focal length when present, else COLMAP's guess, or ``camera_model`` +
    ``camera_params`` (e.g. ``"PINHOLE"``, ``"500,500,320,240"``). ``summary["model"]`` is None when no model
    came out (images that do not overlap). ``mapper_trials``: incremental-mapper reruns with other seeds while
    the largest model misses images or has suspect ones (1 = hloc's single run;
    :func:`~.reconstruction.map_with_trials`). ``repair_cameras``: register images whose camera diverged in
    bundle adjustment again from their prior camera (:func:`~.repair.repair_diverged_cameras`; False = as hloc).
    ``executor``: where the dense pass runs (``matching.main``'s; e.g. a ``RayExecutor``).
    """
    image_dir, outputs = Path(image_dir), Path(outputs)
    stages: dict[str, float] = {}
    names, skipped = list_images(image_dir)
    if skipped:
        logger.warning("Skipping %d files that are not images: %s", len(skipped), ", ".join(skipped[:20])
                       + (" ..." if len(skipped) > 20 else ""))
    if not names:
        raise MappingError(f"no images found in {image_dir}")
    if len(names) < 2:
        raise MappingError(f"only one image in {image_dir} ({names[0]}): mapping needs at least two")
    conf = get_conf(conf) if isinstance(conf, str) else json.loads(json.dumps(conf))
    for key, value in (("variant", variant), ("weights", weights), ("rotations", rotations)):
        if value is not None:
            conf["model"][key] = value
    if resize_max is not None:
        conf["preprocessing"]["resize_max"] = resize_max
    outputs.mkdir(parents=True, exist_ok=True)
    sfm_dir = outputs / "sfm"

    t = time.perf_counter()
    pairs_path = make_pairs(pairs, names, image_dir, outputs, conf, Path(descriptors) if descriptors else None)
    stages["pairs"] = time.perf_counter() - t
    num_pairs = sum(1 for line in pairs_path.read_text().splitlines() if line.strip())
    if num_pairs == 0:
        raise MappingError(f"{pairs_path} has no pairs")

    t = time.perf_counter()
    features, matches = match_dense(conf, pairs_path, image_dir, outputs, max_kps=max_kps, executor=executor)
    stages["matching"] = time.perf_counter() - t

    image_options = {k: v for k, v in (("camera_model", camera_model), ("camera_params", camera_params)) if v}
    timings: dict[str, float] = {}
    rec = reconstruct(sfm_dir, image_dir, pairs_path, features, matches, camera_mode=camera_mode,
                      image_list=names, image_options=image_options or None, mapper_options=mapper_options,
                      mapper=mapper, timings=timings, mapper_trials=mapper_trials, repair_cameras=repair_cameras)
    stages.update(timings)

    summary: dict[str, Any] = {
        "images": str(image_dir), "num_input_images": len(names), "skipped_files": skipped,
        "pairs": str(pairs_path), "num_pairs": num_pairs, "features": str(features), "matches": str(matches),
        "conf": conf, "mapper": mapper, "model": str(sfm_dir) if rec is not None else None,
        "models": _model_sizes(sfm_dir, rec),
    }
    if rec is not None:
        summary.update(summarize(rec, num_input_images=len(names)))
        if viz:
            from .viz import plot_reconstruction, write_html

            t = time.perf_counter()
            summary["picture"] = str(plot_reconstruction(rec, sfm_dir / "reconstruction.png"))
            summary["html"] = str(write_html(rec, sfm_dir / "reconstruction.html"))
            stages["viz"] = time.perf_counter() - t
    summary["seconds"] = {k: round(v, 2) for k, v in stages.items()}
    sfm_dir.mkdir(parents=True, exist_ok=True)
    (sfm_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    """A few lines for people: what was registered, how good it is, where the time went."""
    seconds = ", ".join(f"{k} {v:.1f} s" for k, v in summary["seconds"].items())
    if summary["model"] is None:
        return (f"no model: the {summary['num_input_images']} images did not give a reconstruction "
                f"({summary['num_pairs']} pairs matched; do they overlap?). Time: {seconds}.")
    lines = [f"registered {summary['num_reg_images']} / {summary['num_input_images']} images, "
             f"{summary['num_points3D']} points, {summary['num_observations']} observations, "
             f"mean track length {summary['mean_track_length']:.2f}, "
             f"mean reprojection error {summary['mean_reprojection_error']:.3f} px",
             f"model: {summary['model']}" + (f" ({len(summary['models'])} models found)"
                                             if len(summary["models"]) > 1 else ""),
             f"time: {seconds}"]
    if summary.get("suspect_images"):
        suspect = summary["suspect_images"]
        lines.insert(1, f"warning: {len(suspect)} of the registered images have implausible intrinsics (focal "
                        f"length outside {MIN_FOCAL_LENGTH_RATIO:g}-{MAX_FOCAL_LENGTH_RATIO:g}x the image size or "
                        f"distortion beyond {MAX_EXTRA_PARAM:g}) or no 3-D points, so their poses are not to be "
                        f"trusted: {', '.join(suspect)}")
    if "picture" in summary:
        lines.append(f"picture: {summary['picture']}  interactive: {summary['html']}")
    return "\n".join(lines)


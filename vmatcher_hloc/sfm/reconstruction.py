"""Structure from motion from hloc-layout features and matches (hloc's ``reconstruction.py``).

``main(sfm_dir, image_dir, pairs, features, matches, ...)`` builds ``sfm_dir/database.db``, imports images,
keypoints and matches, verifies the matches with RANSAC and runs one of COLMAP 4's mappers:

* ``"incremental"``: ``pycolmap.incremental_mapping`` (hloc's only mapper; options ``IncrementalPipelineOptions``);
* ``"global"``: ``pycolmap.global_mapping`` (GLOMAP, merged into COLMAP 4; options ``GlobalPipelineOptions``);
* ``"hierarchical"``: ``pycolmap.hierarchical_mapping`` (clusters mapped incrementally and merged; options
  ``HierarchicalPipelineOptions``).

The largest model (most registered images) is moved to ``sfm_dir`` (``cameras.bin``, ``images.bin``,
``points3D.bin``, ``rigs.bin``, ``frames.bin``); the others stay in ``sfm_dir/models/<index>``.
"""

from __future__ import annotations

import copy
import logging
import multiprocessing
import shutil
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import pycolmap
from tqdm import tqdm

from ..pairs import parse_pairs, unique_pairs
from .database import (OptionsError, OutputCapture, check_pairs, create_empty_db,
                       estimation_and_geometric_verification, get_image_ids, import_features, import_images,
                       import_matches, make_options, parse_option_args, to_camera_mode, 
                       write_colmap_pairs)
from .repair import repair_diverged_cameras
from .summary import summarize, suspect_images

logger = logging.getLogger(__name__)

MAPPERS: dict[str, tuple[str, str]] = {
    "incremental": ("incremental_mapping", "IncrementalPipelineOptions"),
    "global": ("global_mapping", "GlobalPipelineOptions"),
    "hierarchical": ("hierarchical_mapping", "HierarchicalPipelineOptions"),
}
"""Mapper name -> (pycolmap function, pycolmap options class)."""

#: incremental mapper runs (random seeds 0, 1, ...) tried until one registers every image
DEFAULT_MAPPER_TRIALS = 4

MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin")


def _check_exists(**paths: Path) -> None:
    for what, path in paths.items():
        if not Path(path).exists():
            raise FileNotFoundError(f"{what} not found: {path}")


def mapper_options_for(mapper: str, options: Union[None, Mapping[str, Any], Any] = None) -> Any:
    """The pycolmap pipeline options object of ``mapper``, with hloc's ``num_threads`` default, then ``options``.

    For ``"hierarchical"``, keys of ``IncrementalPipelineOptions`` that the hierarchical options lack are routed
    to its ``incremental_options``, so one ``mapper_options`` dict (e.g. hloc's
    ``dict(ba_refine_focal_length=False)``) works with every mapper where it makes sense.
    """
    if mapper not in MAPPERS:
        raise OptionsError(f"unknown mapper {mapper!r}; choose from {', '.join(MAPPERS)}")
    cls = getattr(pycolmap, MAPPERS[mapper][1])
    if isinstance(options, cls):
        return options
    options = dict(options or {})
    defaults = {"num_threads": min(multiprocessing.cpu_count(), 16)}
    if mapper == "hierarchical":
        top = set(cls().todict())
        nested = {k: options.pop(k) for k in list(options) if k not in top
                  and hasattr(pycolmap.IncrementalPipelineOptions(), k)}
        if nested:
            options["incremental_options"] = {**dict(options.get("incremental_options") or {}), **nested}
    return make_options(cls, {**defaults, **options}, f"{mapper} mapper")


def incremental_mapping(database_path: Path, image_dir: Path, sfm_path: Path,
                        options: Union[None, Mapping[str, Any], Any] = None) -> dict[int, "pycolmap.Reconstruction"]:
    """``pycolmap.incremental_mapping`` with a tqdm bar per model (hloc's wrapper)."""
    options = mapper_options_for("incremental", options)
    with pycolmap.Database.open(database_path) as db:
        num_images = db.num_images()
    bars: list[tqdm] = []

    def restart_progress_bar() -> None:
        if bars:
            bars[-1].close()
        bars.append(tqdm(total=num_images, desc=f"Reconstruction {len(bars)}", unit="images",
                         postfix="registered"))
        bars[-1].update(2)

    try:
        return pycolmap.incremental_mapping(database_path, image_dir, sfm_path, options=options,
                                            initial_image_pair_callback=restart_progress_bar,
                                            next_image_callback=lambda: bars[-1].update(1) if bars else None)
    finally:
        if bars:
            bars[-1].close()


def run_mapper(database_path: Path, image_dir: Path, models_path: Path, mapper: str = "incremental",
               options: Union[None, Mapping[str, Any], Any] = None,
               verbose: bool = False, repair_cameras: bool = True) -> dict[int, "pycolmap.Reconstruction"]:
    """Run one of COLMAP's mappers on a verified database; returns ``{index: Reconstruction}`` (maybe empty).
    ``repair_cameras``: register images whose camera diverged in bundle adjustment again, from their prior
    camera (:func:`~.repair.repair_diverged_cameras`; the repaired models replace COLMAP's in ``models_path``)."""
    opts = mapper_options_for(mapper, options)
    models_path = Path(models_path)
    models_path.mkdir(parents=True, exist_ok=True)
    for old in models_path.iterdir():
        if old.is_dir() and old.name.isdigit():
            shutil.rmtree(old)
    logger.info("Running 3D reconstruction with the %s mapper...", mapper)
    with OutputCapture(verbose):
        if mapper == "incremental":
            models = incremental_mapping(database_path, image_dir, models_path, opts)
        else:
            models = getattr(pycolmap, MAPPERS[mapper][0])(database_path, image_dir, models_path, options=opts)
    models = dict(models)
    if repair_cameras:
        for index, model in models.items():
            repaired, again, dropped = repair_diverged_cameras(model, database_path)
            if again or dropped:
                models[index] = repaired
                shutil.rmtree(models_path / str(index), ignore_errors=True)
                (models_path / str(index)).mkdir(parents=True)
                repaired.write(models_path / str(index))
    return models


def _seeded(mapper: str, options: Any, seed: int) -> Any:
    """A copy of the incremental pipeline ``options`` with COLMAP's random seed set to ``seed``."""
    opts = copy.deepcopy(mapper_options_for(mapper, options))
    opts.random_seed = seed
    opts.mapper.random_seed = seed
    return opts


def map_with_trials(database_path: Path, image_dir: Path, models_path: Path, mapper: str = "incremental",
                    options: Union[None, Mapping[str, Any], Any] = None, verbose: bool = False,
                    trials: int = DEFAULT_MAPPER_TRIALS,
                    repair_cameras: bool = True) -> dict[int, "pycolmap.Reconstruction"]:
    """The incremental mapper run with random seeds 0, 1, ... until a model registers every image soundly, at
    most ``trials`` times; the run whose largest model registers most images soundly (then has most points) is
    kept. An image counts as soundly registered unless :func:`~.summary.suspect_images` names it (a camera whose
    bundle adjustment diverged, or no 3-D points).

    COLMAP's incremental mapper commits to its first initial pair that passes its checks; on wide-baseline
    photo collections a poor one leaves a two-image model that nothing else registers to, while another run
    starts from a pair that registers everything. The seeds make single-threaded runs repeatable; with several
    threads COLMAP's runs still vary, so the retries make a complete model likely, not certain. Other mappers,
    and options that set ``random_seed`` themselves (a dict key, or a pipeline options object's field), run once.
    Each run's models are repaired (``repair_cameras``, see :func:`run_mapper`) before they are ranked.
    """
    user_seed = ("random_seed" in options if isinstance(options, Mapping)
                 else options is not None and getattr(options, "random_seed", -1) != -1)  # -1: COLMAP's "unset"
    if mapper != "incremental" or trials <= 1 or user_seed:
        return run_mapper(database_path, image_dir, models_path, mapper, options, verbose, repair_cameras)
    with pycolmap.Database.open(database_path) as db:
        num_images = db.num_images()
    best, best_key, best_seed = {}, (-1, -1), 0
    for seed in range(trials):
        models = run_mapper(database_path, image_dir, models_path, mapper, _seeded(mapper, options, seed), verbose,
                            repair_cameras)
        key = max(((r.num_reg_images() - len(suspect_images(r)), r.num_points3D()) for r in models.values()),
                  default=(0, 0))
        logger.info("Mapper seed %d: largest model %d / %d images soundly registered, %d points.", seed, key[0],
                    num_images, key[1])
        if key > best_key:
            best, best_key, best_seed = models, key, seed
        if key[0] >= num_images:
            break
    if best_seed != seed:  # the models folder holds the last run's: put the kept run's there
        _rewrite_models(models_path, best)
    return best


def _rewrite_models(models_path: Path, models: Mapping[int, "pycolmap.Reconstruction"]) -> None:
    for old in models_path.iterdir():
        if old.is_dir() and old.name.isdigit():
            shutil.rmtree(old)
    for index, model in models.items():
        (models_path / str(index)).mkdir(parents=True, exist_ok=True)
        model.write(models_path / str(index))


def run_reconstruction(sfm_dir: Path, database_path: Path, image_dir: Path, verbose: bool = False,
                       options: Union[None, Mapping[str, Any], Any] = None,
                       mapper: str = "incremental",
                       mapper_trials: int = DEFAULT_MAPPER_TRIALS,
                       repair_cameras: bool = True) -> Optional["pycolmap.Reconstruction"]:
    """Map (:func:`map_with_trials`), then move the largest model to ``sfm_dir`` (hloc); None, with an error
    log, when no model came out."""
    sfm_dir = Path(sfm_dir)
    models_path = sfm_dir / "models"
    stale = [sfm_dir / name for name in MODEL_FILES if (sfm_dir / name).exists()]
    if stale:
        logger.warning("Removing the model files of an earlier run from %s.", sfm_dir)
        for path in stale:
            path.unlink()
    reconstructions = map_with_trials(database_path, image_dir, models_path, mapper, options, verbose, mapper_trials,
                                      repair_cameras)
    if len(reconstructions) == 0:
        logger.error("Could not reconstruct any model!")
        return None
    logger.info("Reconstructed %d model(s).", len(reconstructions))
    largest_index = max(reconstructions, key=lambda i: (reconstructions[i].num_reg_images(), -i))
    largest = reconstructions[largest_index]
    if largest.num_reg_images() == 0:
        logger.error("Could not reconstruct any model! (no registered images)")
        return None
    logger.info("Largest model is #%d with %d images.", largest_index, largest.num_reg_images())
    source = models_path / str(largest_index)
    if not source.is_dir():
        source.mkdir(parents=True)
        largest.write(source)
    for path in source.iterdir():
        if path.is_file():
            shutil.move(str(path), str(sfm_dir / path.name))
    missing = [name for name in MODEL_FILES if not (sfm_dir / name).exists()]
    if missing:
        largest.write(sfm_dir)
    return largest


def main(sfm_dir: Path, image_dir: Path, pairs: Path, features: Path, matches: Path,
         camera_mode: Union[str, "pycolmap.CameraMode"] = pycolmap.CameraMode.AUTO, verbose: bool = False,
         skip_geometric_verification: bool = False, min_match_score: Optional[float] = None,
         image_list: Optional[Sequence[str]] = None, image_options: Optional[Mapping[str, Any]] = None,
         mapper_options: Optional[Mapping[str, Any]] = None,
         mapper: str = "incremental", timings: Optional[dict[str, float]] = None,
         mapper_trials: int = DEFAULT_MAPPER_TRIALS,
         repair_cameras: bool = True) -> Optional["pycolmap.Reconstruction"]:
    """hloc's ``reconstruction.main``: database, import, verification, mapping; returns the largest model or None.

    ``image_options`` go to ``pycolmap.ImageReaderOptions`` (``camera_model``, ``camera_params``, ...),
    ``mapper_options`` to the options class of ``mapper`` (see :data:`MAPPERS`). ``timings``, when given,
    receives the seconds of each step (``database``, ``verification``, ``mapping``). ``mapper_trials``: how
    many seeded runs of the incremental mapper may be tried until one registers every image
    (:func:`map_with_trials`; 1 = a single run, as hloc). ``repair_cameras``: register images whose camera
    diverged in bundle adjustment again from their prior camera (:func:`~.repair.repair_diverged_cameras`;
    False = as hloc).
    """
    timings = {} if timings is None else timings
    clock = time.perf_counter()
    sfm_dir, image_dir = Path(sfm_dir), Path(image_dir)
    pairs, features, matches = Path(pairs), Path(features), Path(matches)
    _check_exists(features=features, pairs=pairs, matches=matches, image_dir=image_dir)
    mapper_options_for(mapper, mapper_options)  # fail on bad options before any work
    if skip_geometric_verification and mapper == "global":
        raise OptionsError("the global mapper needs the relative poses estimated by geometric verification; "
                           "skip_geometric_verification works with the incremental and hierarchical mappers only")

    sfm_dir.mkdir(parents=True, exist_ok=True)
    database = sfm_dir / "database.db"
    logger.info("Writing COLMAP logs to %s", sfm_dir / "colmap.LOG.*")
    pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(sfm_dir / "colmap.LOG."))

    create_empty_db(database)
    import_images(image_dir, database, to_camera_mode(camera_mode), image_list, image_options)
    image_ids = get_image_ids(database)
    where = "the image list" if image_list else f"the image folder {image_dir}"
    check_pairs(unique_pairs(parse_pairs(pairs), skip_self=True), image_ids, features, pairs, where=where)
    with pycolmap.Database.open(database) as db:
        import_features(image_ids, db, features)
        written = import_matches(image_ids, db, pairs, matches, min_match_score, skip_geometric_verification)
    timings["database"] = time.perf_counter() - clock
    clock = time.perf_counter()
    if not skip_geometric_verification and written:
        colmap_pairs = write_colmap_pairs(written, sfm_dir / "pairs-colmap.txt")
        try:
            estimation_and_geometric_verification(database, colmap_pairs, verbose)
        finally:
            colmap_pairs.unlink()
    timings["verification"] = time.perf_counter() - clock
    clock = time.perf_counter()
    reconstruction = run_reconstruction(sfm_dir, database, image_dir, verbose, mapper_options, mapper, mapper_trials,
                                        repair_cameras)
    timings["mapping"] = time.perf_counter() - clock
    if reconstruction is not None:
        logger.info("Reconstruction statistics:\n%s\n\tnum_input_images = %d", reconstruction.summary(),
                    len(image_ids))
        stats = summarize(reconstruction, num_input_images=len(image_ids))
        logger.info("Registered %d/%d images, %d points, mean track length %.2f, mean reprojection error %.3f px.",
                    stats["num_reg_images"], len(image_ids), stats["num_points3D"], stats["mean_track_length"],
                    stats["mean_reprojection_error"])
        if stats["suspect_images"]:
            logger.warning("%d of the registered images have implausible intrinsics (COLMAP's limits) or no 3-D "
                           "points; their poses are not to be trusted: %s", len(stats["suspect_images"]),
                           ", ".join(stats["suspect_images"]))
    return reconstruction


__all__ = ["main", "run_reconstruction", "run_mapper", "incremental_mapping", "mapper_options_for", "MAPPERS",
           "MODEL_FILES", "create_empty_db", "import_images", "get_image_ids", "import_features", "import_matches",
           "estimation_and_geometric_verification", "OutputCapture", "parse_option_args"]

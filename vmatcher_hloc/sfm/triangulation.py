"""Triangulation of hloc-layout matches from known camera poses (hloc's ``triangulation.py``).

``main(sfm_dir, reference_model, image_dir, pairs, features, matches, ...)`` copies the reference model's cameras,
rigs, frames and images (same ids) into ``sfm_dir/database.db``, imports keypoints and matches, keeps the matches
that agree with the known epipolar geometry (or re-estimates it with RANSAC), and runs
``pycolmap.triangulate_points`` with the reference poses fixed.

pycolmap 4.2 trap, guarded here: hloc writes ``TwoViewGeometry(inlier_matches=...)`` without a ``config``; such
pairs stay ``UNDEFINED``, the triangulator ignores them and the model has no points. Every verified pair written
here carries ``TwoViewGeometryConfiguration.CALIBRATED`` (the poses, hence E, are known).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import pycolmap

from ..pairs import parse_pairs, unique_pairs
from .database import (OptionsError, OutputCapture, ReferenceModelError, TwoViewConfig, check_pairs,
                       create_db_from_model, estimation_and_geometric_verification, geometric_verification,
                       import_features, import_matches, make_options, parse_option_args, 
                       write_colmap_pairs)
from .summary import summarize

logger = logging.getLogger(__name__)


def _check_exists(**paths: Path) -> None:
    for what, path in paths.items():
        if not Path(path).exists():
            raise FileNotFoundError(f"{what} not found: {path}")


def load_reference(reference_model: Union[Path, "pycolmap.Reconstruction"]) -> "pycolmap.Reconstruction":
    """The reference model (a COLMAP model folder, binary or text, or a Reconstruction); must have posed images."""
    if isinstance(reference_model, pycolmap.Reconstruction):
        reference = reference_model
    else:
        reference = pycolmap.Reconstruction(Path(reference_model))
    if reference.num_images() == 0:
        raise ReferenceModelError(f"reference model {reference_model} has no images")
    unposed = [image.name for image in reference.images.values() if not image.has_pose]
    if unposed:
        raise ReferenceModelError(f"reference model {reference_model}: {len(unposed)} images have no pose, e.g. "
                           f"{unposed[:3]}; triangulation needs every image posed")
    return reference


def run_triangulation(model_path: Path, database_path: Path, image_dir: Path,
                      reference_model: "pycolmap.Reconstruction", verbose: bool = False,
                      options: Union[None, Mapping[str, Any], "pycolmap.IncrementalPipelineOptions"] = None
                      ) -> "pycolmap.Reconstruction":
    """``pycolmap.triangulate_points`` with the reference poses (points cleared first, intrinsics kept fixed)."""
    model_path = Path(model_path)
    model_path.mkdir(parents=True, exist_ok=True)
    logger.info("Running 3D triangulation...")
    opts = make_options(pycolmap.IncrementalPipelineOptions, options, "triangulation (incremental pipeline)")
    with OutputCapture(verbose):
        return pycolmap.triangulate_points(reference_model, database_path, image_dir, model_path, options=opts)


def main(sfm_dir: Path, reference_model: Union[Path, "pycolmap.Reconstruction"], image_dir: Path, pairs: Path,
         features: Path, matches: Path, skip_geometric_verification: bool = False,
         estimate_two_view_geometries: bool = False, min_match_score: Optional[float] = None,
         verbose: bool = False, mapper_options: Optional[Mapping[str, Any]] = None,
         max_error: float = 4.0) -> "pycolmap.Reconstruction":
    """hloc's ``triangulation.main``: 3-D points for the known poses of ``reference_model``; model in ``sfm_dir``.

    Verification: by default the known-pose epipolar check with ``max_error`` px (scaled by the keypoints'
    ``uncertainty``); ``estimate_two_view_geometries`` re-estimates with RANSAC instead; with
    ``skip_geometric_verification`` every match counts as an inlier. ``mapper_options`` are
    ``IncrementalPipelineOptions`` fields (e.g. ``{"triangulation": {"min_angle": 1.0}}``).
    """
    sfm_dir, image_dir = Path(sfm_dir), Path(image_dir)
    pairs, features, matches = Path(pairs), Path(features), Path(matches)
    if not isinstance(reference_model, pycolmap.Reconstruction):
        _check_exists(reference_model=Path(reference_model))
    _check_exists(features=features, pairs=pairs, matches=matches, image_dir=image_dir)
    make_options(pycolmap.IncrementalPipelineOptions, mapper_options, "triangulation (incremental pipeline)")

    sfm_dir.mkdir(parents=True, exist_ok=True)
    database = sfm_dir / "database.db"
    reference = load_reference(reference_model)

    image_ids = create_db_from_model(reference, database)
    check_pairs(unique_pairs(parse_pairs(pairs), skip_self=True), image_ids, features, pairs,
                where="the reference model")
    with pycolmap.Database.open(database) as db:
        import_features(image_ids, db, features)
        written = import_matches(image_ids, db, pairs, matches, min_match_score, skip_geometric_verification,
                                 config=TwoViewConfig.CALIBRATED)
    if not skip_geometric_verification and written:
        if estimate_two_view_geometries:
            colmap_pairs = write_colmap_pairs(written, sfm_dir / "pairs-colmap.txt")
            try:
                estimation_and_geometric_verification(database, colmap_pairs, verbose)
            finally:
                colmap_pairs.unlink()
        else:
            with pycolmap.Database.open(database) as db:
                geometric_verification(image_ids, reference, db, features, pairs, matches, max_error=max_error,
                                       min_match_score=min_match_score)
    reconstruction = run_triangulation(sfm_dir, database, image_dir, reference, verbose, mapper_options)
    logger.info("Finished the triangulation with statistics:\n%s", reconstruction.summary())
    stats = summarize(reconstruction)
    if stats["num_points3D"] == 0:
        logger.warning("The triangulation produced no 3D points (no verified matches, or poses that disagree "
                       "with the matches).")
    return reconstruction


__all__ = ["main", "run_triangulation", "load_reference", "parse_option_args", "create_db_from_model",
           "import_features", "import_matches", "geometric_verification", "estimation_and_geometric_verification",
           "OutputCapture"]

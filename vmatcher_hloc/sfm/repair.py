"""Repair of registered images whose camera diverged in bundle adjustment.

With one camera per image (``camera_mode`` auto on photos without shared EXIF), COLMAP's incremental mapper
sometimes refines a weakly constrained image's camera to something absurd (a 40 px or a 1.2 Mpx focal length,
a radial distortion beyond -1) or leaves an image registered without a single 3-D point. Such an image keeps
its registration, with a wrong pose and wrong points. :func:`repair_diverged_cameras` takes these images out,
puts their cameras back to the database's prior (EXIF, or COLMAP's 1.2 x the long side), and registers them
again with COLMAP's own incremental mapper: absolute pose from the model's points, triangulation,
retriangulation, global refinement with the repaired cameras held fixed, and finally one bundle adjustment
with them free, kept only if none of them diverges again.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pycolmap

from .summary import MAX_EXTRA_PARAM, MAX_FOCAL_LENGTH_RATIO, MIN_FOCAL_LENGTH_RATIO

logger = logging.getLogger(__name__)

#: COLMAP's ``IncrementalMapperOptions.filter_max_reproj_error`` (px): observations beyond it are dropped
MAX_REPROJECTION_ERROR = 4.0


def diverged(camera: "pycolmap.Camera") -> bool:
    """Whether the camera's intrinsics fail COLMAP's own plausibility limits."""
    return camera.has_bogus_params(MIN_FOCAL_LENGTH_RATIO, MAX_FOCAL_LENGTH_RATIO, MAX_EXTRA_PARAM)


def _bundle_adjust(rec: "pycolmap.Reconstruction") -> None:
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    pycolmap.create_default_bundle_adjuster(options, config, rec).solve()


def _filter_observations(rec: "pycolmap.Reconstruction", max_error: float = MAX_REPROJECTION_ERROR) -> int:
    """Drop observations that reproject beyond ``max_error`` px or lie behind their camera, and points left with
    fewer than two; returns how many observations went."""
    dropped = 0
    for point_id in list(rec.point3D_ids()):
        point = rec.points3D[point_id]
        bad = []
        for element in point.track.elements:
            image = rec.images[element.image_id]
            projected = image.project_point(point.xyz)
            observed = image.points2D[element.point2D_idx].xy
            if projected is None or np.linalg.norm(projected - observed) > max_error:
                bad.append((element.image_id, element.point2D_idx))
        if not bad:
            continue
        if point.track.length() - len(bad) < 2:
            dropped += point.track.length()
            rec.delete_point3D(point_id)
        else:
            for image_id, point2D_idx in bad:
                rec.delete_observation(image_id, point2D_idx)
            dropped += len(bad)
    rec.update_point_3d_errors()
    return dropped


def _register_again(rec: "pycolmap.Reconstruction", database_path: Path, image_ids: list[int]) -> None:
    """COLMAP's incremental mapper on ``rec`` (these images already taken out): register them, triangulate,
    retriangulate, and refine globally with their cameras constant."""
    options = pycolmap.IncrementalPipelineOptions()
    with pycolmap.Database.open(database_path) as db:
        cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions(
            min_num_matches=options.min_num_matches))
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(rec)
    register = options.get_mapper()
    register.abs_pose_refine_extra_params = False  # the prior's distortion (0) until every image is back
    triangulation = options.get_triangulation()
    for image_id in image_ids:
        if mapper.register_next_image(register, image_id):
            mapper.triangulate_image(triangulation, image_id)
    mapper.retriangulate(triangulation)
    refine = options.get_mapper()
    refine.constant_cameras = {rec.images[i].camera_id for i in image_ids}
    mapper.iterative_global_refinement(options.ba_global_max_refinements, options.ba_global_max_refinement_change,
                                       refine, options.get_global_bundle_adjustment(), triangulation, False)
    mapper.filter_points(options.get_mapper())
    mapper.end_reconstruction(False)


def repair_diverged_cameras(rec: "pycolmap.Reconstruction", database_path: str | Path
                            ) -> tuple["pycolmap.Reconstruction", list[str], list[str]]:
    """``(model, repaired, dropped)``: the model with its unsound images registered again, the names of those
    that registered again soundly, and of those that did not and are no longer registered.

    An image is unsound when its camera has diverged (:func:`diverged`) or it observes no 3-D point.
    ``database_path``: the database the model was mapped from (its cameras are the priors, its matches the
    correspondences). The input model is not changed; it comes back as it was when nothing is unsound, or when
    every registered image is (there is nothing sound to register them to).
    """
    unsound = [image_id for image_id in rec.reg_image_ids()
               if diverged(rec.cameras[rec.images[image_id].camera_id]) or rec.images[image_id].num_points3D == 0]
    if not unsound or len(unsound) == rec.num_reg_images():
        return rec, [], []
    names = {image_id: rec.images[image_id].name for image_id in unsound}
    fixed = pycolmap.Reconstruction(rec)
    with pycolmap.Database.open(database_path) as db:
        for image_id in unsound:
            image = fixed.images[image_id]
            fixed.deregister_frame(image.frame_id)
            fixed.cameras[image.camera_id].params = db.read_camera(image.camera_id).params
    _register_again(fixed, Path(database_path), unsound)
    back = [i for i in unsound if fixed.exists_image(i) and fixed.images[i].has_pose]
    released = pycolmap.Reconstruction(fixed)
    _bundle_adjust(released)
    if any(diverged(released.cameras[released.images[i].camera_id]) for i in back):
        logger.info("Cameras of %s diverge again when refined; they keep the intrinsics of their registration.",
                    ", ".join(names[i] for i in back))
    else:
        fixed = released
        _filter_observations(fixed)
    repaired = sorted(names[i] for i in back if fixed.images[i].num_points3D > 0)
    dropped = sorted(set(names.values()) - set(repaired))
    for name in dropped:  # registered again without points, or not at all: no longer registered
        image = fixed.find_image_with_name(name)
        if image is not None and image.has_pose:
            fixed.deregister_frame(image.frame_id)
    if repaired:
        logger.info("Registered again, with their cameras reset to the prior: %s (model: %d points, mean "
                    "reprojection error %.3f px).", ", ".join(repaired), fixed.num_points3D(),
                    fixed.compute_mean_reprojection_error())
    if dropped:
        logger.warning("Could not register %s again after their cameras diverged; they are left out of the "
                       "model.", ", ".join(dropped))
    return fixed, repaired, dropped


__all__ = ["repair_diverged_cameras", "diverged", "MAX_REPROJECTION_ERROR"]

"""A JSON-ready description of a COLMAP reconstruction (what ``reconstruction.summary()`` prints, as numbers)."""

from __future__ import annotations

import math
from typing import Any, Optional

import pycolmap


#: COLMAP's own limits for plausible intrinsics (``IncrementalPipelineOptions`` defaults): focal length within
#: these ratios of the image size, every extra (distortion) parameter at most this in magnitude
MIN_FOCAL_LENGTH_RATIO, MAX_FOCAL_LENGTH_RATIO, MAX_EXTRA_PARAM = 0.1, 10.0, 1.0


def suspect_images(reconstruction: "pycolmap.Reconstruction") -> list[str]:
    """Names of the registered images whose registration is not to be trusted: their camera's intrinsics are
    implausible by COLMAP's own limits, or they observe no 3-D point. The incremental mapper can end with such
    images when bundle adjustment of per-image cameras diverges (a 40 px focal length, say); they still count
    as registered in ``num_reg_images``."""
    suspect = []
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        camera = reconstruction.cameras[image.camera_id]
        if image.num_points3D == 0 or camera.has_bogus_params(MIN_FOCAL_LENGTH_RATIO, MAX_FOCAL_LENGTH_RATIO,
                                                              MAX_EXTRA_PARAM):
            suspect.append(image.name)
    return sorted(suspect)


def _finite(value: float) -> Optional[float]:
    value = float(value)
    return value if math.isfinite(value) else None


def summarize(reconstruction: "pycolmap.Reconstruction", num_input_images: Optional[int] = None) -> dict[str, Any]:
    """Counts and quality figures of a model: registered images (of the input), points, observations, track
    length, reprojection error (px), cameras; plain ints/floats (None where undefined) for ``json.dump``."""
    rec = reconstruction
    num_points = rec.num_points3D()
    out: dict[str, Any] = {
        "num_reg_images": int(rec.num_reg_images()),
        "num_images": int(rec.num_images()),
        "num_input_images": None if num_input_images is None else int(num_input_images),
        "num_cameras": int(rec.num_cameras()),
        "num_rigs": int(rec.num_rigs()),
        "num_frames": int(rec.num_frames()),
        "num_reg_frames": int(rec.num_reg_frames()),
        "num_points3D": int(num_points),
        "num_observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if num_points else 0.0,
        "mean_observations_per_reg_image": float(rec.compute_mean_observations_per_reg_image())
        if rec.num_reg_images() else 0.0,
        "mean_reprojection_error": _finite(rec.compute_mean_reprojection_error()) if num_points else None,
    }
    registered = {image.name for image in rec.images.values() if image.has_pose}
    out["registered_images"] = sorted(registered)
    out["suspect_images"] = suspect_images(rec)
    out["cameras"] = {int(cid): {"model": cam.model.name, "width": int(cam.width), "height": int(cam.height),
                                 "params": [float(p) for p in cam.params]} for cid, cam in rec.cameras.items()}
    return out


__all__ = ["summarize", "suspect_images"]

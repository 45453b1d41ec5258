"""COLMAP database I/O for hloc-layout features and matches, for pycolmap 4.2.

The functions keep hloc's names, arguments and order of operations (``create_empty_db``, ``import_images``,
``get_image_ids``, ``create_db_from_model``, ``import_features``, ``import_matches``,
``estimation_and_geometric_verification``, ``geometric_verification``), so an hloc script ports by changing its
imports. Differences from upstream, all deliberate:

* every two-view geometry written here carries a ``config``; pycolmap 4.2 drops pairs whose config is
  ``UNDEFINED`` (hloc's default), which makes hloc's triangulation return a model without points;
* inputs are checked before anything reaches COLMAP (a failed COLMAP check aborts the whole Python process):
  unknown images, images missing from the features file, missing pairs and out-of-range match indices raise a
  :class:`SfMInputError` that names the file and the pair or image at fault;
* self-pairs are skipped with a warning; ``min_match_score`` also applies to the known-pose verification;
* the known-pose epipolar check works in COLMAP pixel coordinates (hloc keypoints + 0.5), which matches the
  reference cameras' principal point (hloc omits the +0.5 there).
"""

from __future__ import annotations

import ast
import copy
import functools
import logging
import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import pycolmap
from tqdm import tqdm

from ..errors import HDF5FileError, ImageError, VMatcherError
from ..h5io import get_keypoints, get_matches, list_feature_names
from ..pairs import parse_pairs, unique_pairs
from .compat import cam_from_world

logger = logging.getLogger(__name__)

Pair = tuple[str, str]
TwoViewConfig = pycolmap.TwoViewGeometryConfiguration

VERIFY_OPTIONS: dict[str, Any] = {"ransac": {"max_num_trials": 20000, "min_inlier_ratio": 0.1}}
"""hloc's options for ``pycolmap.verify_matches`` (RANSAC estimation of E/F/H)."""


class SfMInputError(VMatcherError):
    """Base class of the input problems found while building a COLMAP database."""


class UnknownImageError(SfMInputError):
    """A pair names an image that is not in the database (image folder / image list / reference model)."""


class MissingFeaturesError(SfMInputError):
    """An image needed by a pair has no ``keypoints`` in the features file."""


class MissingPairError(SfMInputError):
    """A pair of the pairs file is absent from the matches file (in all four hloc key forms)."""


class InvalidMatchesError(SfMInputError):
    """A pair's matches point at keypoints that do not exist."""


class ReferenceModelError(SfMInputError):
    """A reference model for triangulation is empty or has images without a pose."""


class OptionsError(SfMInputError):
    """An option name or value is not accepted by the pycolmap options class it is meant for."""


class OutputCapture:
    """Silence COLMAP's stderr log unless ``verbose`` (hloc's ``OutputCapture``); restores the previous state."""

    def __init__(self, verbose: bool):
        self.verbose = verbose
        self._previous: Optional[bool] = None

    def __enter__(self) -> "OutputCapture":
        if not self.verbose:
            self._previous = pycolmap.logging.alsologtostderr
            pycolmap.logging.alsologtostderr = False
        return self

    def __exit__(self, *args) -> None:
        if self._previous is not None:
            pycolmap.logging.alsologtostderr = self._previous
            self._previous = None


# ---------------------------------------------------------------------------------------------------------------
# options

def make_options(cls: type, options: Union[None, Mapping[str, Any], Any], what: str) -> Any:
    """Build a pycolmap options object from a (nested) dict, naming any key the class does not have.

    pycolmap also accepts plain dicts, but it reports a wrong key as a bare ``TypeError``; this says which key of
    which options class is at fault. An instance of ``cls`` is returned unchanged.
    """
    if isinstance(options, cls):
        return options
    obj = cls()
    _apply_options(obj, dict(options or {}), what)
    return obj


def _apply_options(obj: Any, options: Mapping[str, Any], what: str) -> None:
    for key, value in options.items():
        if not hasattr(obj, key):
            allowed = ", ".join(sorted(k for k in obj.todict())) if hasattr(obj, "todict") else "?"
            raise OptionsError(f"unknown {what} option {key!r}; allowed: {allowed}")
        current = getattr(obj, key)
        if isinstance(value, Mapping) and hasattr(current, "todict"):
            _apply_options(current, value, f"{what}.{key}")
            setattr(obj, key, current)
            continue
        if key == "camera_params" and not isinstance(value, str):
            value = ",".join(repr(float(v)) for v in value)
        try:
            setattr(obj, key, value)
        except (TypeError, ValueError) as exc:
            raise OptionsError(f"invalid value {value!r} for {what} option {key!r} "
                               f"(current value {current!r}): {exc}") from None


def parse_option_args(args: list[str], default_options: Any) -> dict[str, Any]:
    """``key=value`` strings -> options dict, checked against ``default_options`` (hloc's CLI helper).

    Values are Python literals (``ast.literal_eval``, not hloc's ``eval``); a value that is not a literal is kept
    as a string. Nested fields use dots: ``triangulation.min_angle=1.0``.
    """
    options: dict[str, Any] = {}
    for arg in args:
        key, sep, raw = arg.partition("=")
        if not sep or not key:
            raise OptionsError(f"option {arg!r}: expected key=value")
        target, obj, parts = options, default_options, key.split(".")
        for part in parts[:-1]:
            if not hasattr(obj, part):
                raise OptionsError(f"unknown option {key!r} for {type(default_options).__name__}")
            obj = getattr(obj, part)
            target = target.setdefault(part, {})
        leaf = parts[-1]
        if not hasattr(obj, leaf):
            raise OptionsError(f"unknown option {key!r} for {type(default_options).__name__}; allowed: "
                               f"{', '.join(sorted(obj.todict())) if hasattr(obj, 'todict') else '?'}")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        current = getattr(obj, leaf)
        if isinstance(current, bool) and not isinstance(value, bool):
            raise OptionsError(f"option {key!r}: expected True or False, got {raw!r}")
        if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        target[leaf] = value
    return options


def to_camera_mode(camera_mode: Union[str, "pycolmap.CameraMode"]) -> "pycolmap.CameraMode":
    """``pycolmap.CameraMode`` from itself or a case-insensitive name (``auto``, ``single``, ``per_folder``, ...)."""
    if isinstance(camera_mode, pycolmap.CameraMode):
        return camera_mode
    members = pycolmap.CameraMode.__members__
    key = str(camera_mode).upper().replace("-", "_")
    if key not in members:
        raise OptionsError(f"unknown camera_mode {camera_mode!r}; choose from {', '.join(members).lower()}")
    return members[key]


# ---------------------------------------------------------------------------------------------------------------
# database creation

def create_empty_db(database_path: Path) -> None:
    """Create an empty COLMAP database, deleting an existing one (hloc)."""
    database_path = Path(database_path)
    if database_path.exists():
        logger.warning("The database already exists, deleting it.")
        database_path.unlink()
    logger.info("Creating an empty database...")
    database_path.parent.mkdir(parents=True, exist_ok=True)
    with pycolmap.Database.open(database_path):
        pass


def import_images(image_dir: Path, database_path: Path, camera_mode: Union[str, "pycolmap.CameraMode"],
                  image_list: Optional[Sequence[str]] = None,
                  options: Union[None, Mapping[str, Any], "pycolmap.ImageReaderOptions"] = None) -> None:
    """Add images and cameras to the database with COLMAP's image reader (hloc ``import_images``).

    ``options`` are ``pycolmap.ImageReaderOptions`` fields, e.g. ``camera_model="PINHOLE"`` and
    ``camera_params="f,f,cx,cy"`` (a list of numbers is accepted too). Without ``camera_params`` COLMAP takes the
    focal length from the EXIF data when present, else ``default_focal_length_factor * max(width, height)``.
    """
    image_dir = Path(image_dir)
    logger.info("Importing images into the database...")
    if not image_dir.is_dir():
        raise ImageError(f"image folder not found: {image_dir}")
    if not any(image_dir.iterdir()):
        raise ImageError(f"No images found in {image_dir}.")
    if image_list:
        missing = [name for name in image_list if not (image_dir / name).is_file()]
        if missing:
            raise ImageError(f"{len(missing)} images of the image list are not in {image_dir}, e.g. {missing[:3]}")
    reader_options = make_options(pycolmap.ImageReaderOptions, options, "image reader")
    with pycolmap.ostream():
        pycolmap.import_images(database_path, image_dir, to_camera_mode(camera_mode),
                               image_names=list(image_list or []), options=reader_options)


def get_image_ids(database_path: Path) -> dict[str, int]:
    """``{image name: image id}`` of the database (hloc)."""
    with pycolmap.Database.open(database_path) as db:
        return {image.name: image.image_id for image in db.read_all_images()}


def create_db_from_model(reconstruction: "pycolmap.Reconstruction", database_path: Path) -> dict[str, int]:
    """New database holding the model's cameras, rigs, frames and images with their ids (hloc).

    pycolmap 4.x keeps poses on frames (``rig_from_world``); the database stores no poses, the triangulator reads
    them from the reconstruction. Ids are kept so that database and model refer to the same images. The cameras
    are marked as having a prior focal length (their intrinsics are known), so that RANSAC verification
    (``estimate_two_view_geometries``) estimates essential matrices (CALIBRATED) rather than fundamental ones.
    """
    database_path = Path(database_path)
    if database_path.exists():
        logger.warning("The database already exists, deleting it.")
        database_path.unlink()
    database_path.parent.mkdir(parents=True, exist_ok=True)
    with pycolmap.Database.open(database_path) as db:
        for camera in reconstruction.cameras.values():
            camera = copy.copy(camera)
            camera.has_prior_focal_length = True
            db.write_camera(camera, use_camera_id=True)
        for rig in reconstruction.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in reconstruction.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in reconstruction.images.values():
            db.write_image(image, use_image_id=True)
    return {image.name: image_id for image_id, image in reconstruction.images.items()}


# ---------------------------------------------------------------------------------------------------------------
# pairs, features and matches

def _pair_ids(name0: str, name1: str, image_ids: Mapping[str, int], pairs_path: Path, where: str) -> tuple[int, int]:
    """The database ids of a pair's two images; an error naming the pair when one is not in ``where``."""
    for name in (name0, name1):
        if name not in image_ids:
            raise UnknownImageError(f"pair ({name0}, {name1}) of {pairs_path}: image {name!r} is not in {where}")
    return image_ids[name0], image_ids[name1]


def check_pairs(pairs: Sequence[Pair], image_ids: Mapping[str, int], features_path: Path,
                pairs_path: Optional[Path] = None, where: str = "the database") -> None:
    """Raise if a pair names an image that is not in ``image_ids`` or has no keypoints in the features file."""
    feature_names = set(list_feature_names(features_path))
    src = f" of {pairs_path}" if pairs_path is not None else ""
    for name0, name1 in pairs:
        for name in (name0, name1):
            if name not in image_ids:
                raise UnknownImageError(f"pair ({name0}, {name1}){src}: image {name!r} is not in {where}")
            if name not in feature_names:
                raise MissingFeaturesError(f"pair ({name0}, {name1}){src}: image {name!r} has no keypoints "
                                           f"in the features file {features_path}")


def import_features(image_ids: Mapping[str, int], db: "pycolmap.Database", features_path: Path) -> dict[str, int]:
    """Write every image's keypoints (+0.5: COLMAP's origin is the pixel corner); returns keypoint counts.

    An image that is absent from the features file gets no keypoints and a warning (it cannot be registered);
    :func:`check_pairs` makes sure no pair needs it.
    """
    logger.info("Importing features into the database...")
    available = set(list_feature_names(features_path))
    counts = {}
    missing = []
    for image_name, image_id in tqdm(image_ids.items(), desc="features", unit="images"):
        if image_name not in available:
            missing.append(image_name)
            keypoints = np.zeros((0, 2), np.float32)
        else:
            keypoints = np.asarray(get_keypoints(features_path, image_name), dtype=np.float32).copy()
            if keypoints.ndim != 2 or keypoints.shape[1] < 2:
                raise MissingFeaturesError(f"{features_path}: '{image_name}/keypoints' has shape "
                                           f"{keypoints.shape}, expected (N, 2)")
            keypoints = keypoints[:, :2] + 0.5
        db.write_keypoints(image_id, keypoints)
        counts[image_name] = len(keypoints)
    if missing:
        logger.warning("%d images have no keypoints in %s and cannot be registered, e.g. %s.",
                       len(missing), features_path, missing[:3])
    return counts


def read_pair_matches(matches_path: Path, name0: str, name1: str,
                      min_match_score: Optional[float] = None) -> np.ndarray:
    """Matches (K, 2) ``[idx0, idx1]`` of a pair, filtered by ``scores > min_match_score`` when set (hloc)."""
    try:
        matches, scores = get_matches(matches_path, name0, name1)
    except HDF5FileError:
        raise
    except ValueError:
        raise MissingPairError(f"pair ({name0}, {name1}) is not in the matches file {matches_path} "
                               "(maybe it was matched with a different pairs file)") from None
    except KeyError as exc:
        raise MissingPairError(f"pair ({name0}, {name1}) in {matches_path} lacks {exc}") from None
    if min_match_score:
        matches = matches[scores > min_match_score]
    return np.ascontiguousarray(matches, dtype=np.uint32)


def _check_indices(matches: np.ndarray, n0: int, n1: int, name0: str, name1: str, matches_path: Path) -> None:
    if len(matches) and (int(matches[:, 0].max()) >= n0 or int(matches[:, 1].max()) >= n1):
        raise InvalidMatchesError(
            f"pair ({name0}, {name1}) in {matches_path}: match indices up to ({int(matches[:, 0].max())}, "
            f"{int(matches[:, 1].max())}) but the images have {n0} and {n1} keypoints "
            "(features and matches files from different runs?)")


def two_view_geometry(inlier_matches: np.ndarray, config: "TwoViewConfig") -> "pycolmap.TwoViewGeometry":
    """A ``TwoViewGeometry`` with its ``config`` set (pycolmap 4.2 ignores ``UNDEFINED`` pairs)."""
    tvg = pycolmap.TwoViewGeometry(inlier_matches=np.ascontiguousarray(inlier_matches, dtype=np.uint32))
    tvg.config = config
    return tvg


def import_matches(image_ids: Mapping[str, int], db: "pycolmap.Database", pairs_path: Path, matches_path: Path,
                   min_match_score: Optional[float] = None, skip_geometric_verification: bool = False,
                   config: "TwoViewConfig" = TwoViewConfig.UNCALIBRATED) -> list[Pair]:
    """Write the raw matches of every pair (first occurrence in either order); returns the pairs written.

    With ``skip_geometric_verification`` all matches are also written as verified inliers with ``config``
    (UNCALIBRATED when poses are unknown, CALIBRATED for known poses). ``min_match_score`` keeps matches whose score
    is strictly greater (hloc; 0 or None keeps all).
    """
    logger.info("Importing matches into the database...")
    pairs = unique_pairs(parse_pairs(pairs_path), skip_self=True)
    written = []
    for name0, name1 in tqdm(pairs, desc="matches", unit="pairs"):
        id0, id1 = _pair_ids(name0, name1, image_ids, pairs_path, "the database")
        matches = read_pair_matches(matches_path, name0, name1, min_match_score)
        _check_indices(matches, db.num_keypoints_for_image(id0), db.num_keypoints_for_image(id1),
                       name0, name1, matches_path)
        db.write_matches(id0, id1, matches)
        if skip_geometric_verification:
            db.write_two_view_geometry(id0, id1, two_view_geometry(matches, config))
        written.append((name0, name1))
    return written


def write_colmap_pairs(pairs: Sequence[Pair], path: Path) -> Path:
    """Pairs file for COLMAP's ``verify_matches`` (one ``name0 name1`` per line; COLMAP splits on spaces)."""
    bad = [p for p in pairs if any(c.isspace() for c in p[0] + p[1])]
    if bad:
        raise SfMInputError(f"COLMAP's pair reader cannot handle image names with whitespace, e.g. {bad[0]}; "
                            "rename the images or use skip_geometric_verification")
    Path(path).write_text("\n".join(f"{a} {b}" for a, b in pairs))
    return Path(path)


# ---------------------------------------------------------------------------------------------------------------
# geometric verification

def estimation_and_geometric_verification(database_path: Path, pairs_path: Path, verbose: bool = False,
                                          options: Union[None, Mapping[str, Any],
                                                         "pycolmap.TwoViewGeometryOptions"] = None) -> None:
    """RANSAC verification of the database matches with ``pycolmap.verify_matches`` (hloc's options by default).

    Cameras without a prior focal length (no EXIF, no ``camera_params``) get ``UNCALIBRATED`` (F) geometries,
    cameras with one get ``CALIBRATED`` (E).
    """
    logger.info("Performing geometric verification of the matches...")
    opts = make_options(pycolmap.TwoViewGeometryOptions, VERIFY_OPTIONS if options is None else options,
                        "two-view geometry")
    with OutputCapture(verbose):
        pycolmap.verify_matches(database_path, pairs_path, options=opts)


def compute_epipolar_errors(j_from_i: "pycolmap.Rigid3d", p2d_i: np.ndarray,
                            p2d_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-epipolar-line distances in each image for normalised points (hloc ``utils.geometry``)."""
    j_E_i = pycolmap.essential_matrix_from_pose(j_from_i)
    hi = np.concatenate([p2d_i, np.ones((len(p2d_i), 1))], 1)
    hj = np.concatenate([p2d_j, np.ones((len(p2d_j), 1))], 1)
    l2d_j = hi @ j_E_i.T
    l2d_i = hj @ j_E_i
    dist = np.abs(np.sum(hi * l2d_i, axis=1))
    return dist / np.linalg.norm(l2d_i[:, :2], axis=1), dist / np.linalg.norm(l2d_j[:, :2], axis=1)


def geometric_verification(image_ids: Mapping[str, int], reference: "pycolmap.Reconstruction",
                           db: "pycolmap.Database", features_path: Path, pairs_path: Path, matches_path: Path,
                           max_error: float = 4.0, min_match_score: Optional[float] = None) -> dict[str, Any]:
    """Keep the matches consistent with the KNOWN poses of ``reference`` (hloc's triangulation verification).

    A match is kept iff its distance to the epipolar line of its partner, in normalised coordinates, is at most
    ``cam.cam_from_img_threshold(noise * max_error)`` in both images, ``noise`` being the keypoints'
    ``uncertainty`` attribute (1 px when absent). Verified pairs are written as ``CALIBRATED`` two-view geometries;
    pairs without matches get an empty ``UNDEFINED`` one. Returns per-pair inlier counts and ratios.
    """
    logger.info("Performing geometric verification of the matches...")
    pairs = unique_pairs(parse_pairs(pairs_path), skip_self=True)

    @functools.lru_cache(maxsize=256)
    def normalised(name: str) -> tuple[np.ndarray, float]:
        image = reference.images[image_ids[name]]
        camera = reference.cameras[image.camera_id]
        kps, noise = get_keypoints(features_path, name, return_uncertainty=True)
        kps = np.asarray(kps, dtype=np.float64)[:, :2] + 0.5
        kps = np.asarray(camera.cam_from_img(kps)) if len(kps) else np.zeros((0, 2))
        return kps, 1.0 if noise is None else float(noise)

    stats: dict[Pair, tuple[int, int]] = {}
    for name0, name1 in tqdm(pairs, desc="verification", unit="pairs"):
        id0, id1 = _pair_ids(name0, name1, image_ids, pairs_path, "the reference model")
        matches = read_pair_matches(matches_path, name0, name1, min_match_score)
        if len(matches) == 0:
            db.write_two_view_geometry(id0, id1, pycolmap.TwoViewGeometry())
            stats[(name0, name1)] = (0, 0)
            continue
        (kps0, noise0), (kps1, noise1) = normalised(name0), normalised(name1)
        _check_indices(matches, len(kps0), len(kps1), name0, name1, matches_path)
        image0, image1 = reference.images[id0], reference.images[id1]
        cam0, cam1 = reference.cameras[image0.camera_id], reference.cameras[image1.camera_id]
        cam1_from_cam0 = cam_from_world(image1) * cam_from_world(image0).inverse()
        errors0, errors1 = compute_epipolar_errors(cam1_from_cam0, kps0[matches[:, 0]], kps1[matches[:, 1]])
        valid = np.logical_and(errors0 <= cam0.cam_from_img_threshold(noise0 * max_error),
                               errors1 <= cam1.cam_from_img_threshold(noise1 * max_error))
        inliers = matches[valid]
        config = TwoViewConfig.CALIBRATED if len(inliers) else TwoViewConfig.UNDEFINED
        db.write_two_view_geometry(id0, id1, two_view_geometry(inliers, config))
        stats[(name0, name1)] = (int(valid.sum()), len(matches))
    ratios = [k / n for k, n in stats.values() if n]
    if ratios:
        logger.info("mean/med/min/max valid matches %.2f/%.2f/%.2f/%.2f%%.", np.mean(ratios) * 100,
                    np.median(ratios) * 100, np.min(ratios) * 100, np.max(ratios) * 100)
    else:
        logger.warning("No pair has any match to verify.")
    return {"pairs": {f"{a} {b}": {"inliers": k, "matches": n} for (a, b), (k, n) in stats.items()},
            "num_inliers": sum(k for k, _ in stats.values()), "num_matches": sum(n for _, n in stats.values()),
            "mean_inlier_ratio": float(np.mean(ratios)) if ratios else math.nan}


def read_two_view_geometries(database_path: Path) -> dict[Pair, "pycolmap.TwoViewGeometry"]:
    """``{(name0, name1): TwoViewGeometry}`` of a database (names in the stored, id-ascending order)."""
    with pycolmap.Database.open(database_path) as db:
        names = {image.image_id: image.name for image in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
    out = {}
    for pair_id, tvg in zip(pair_ids, geometries):
        id0, id1 = pycolmap.pair_id_to_image_pair(pair_id)
        out[(names[id0], names[id1])] = tvg
    return out


__all__ = ["SfMInputError", "UnknownImageError", "MissingFeaturesError", "MissingPairError", "InvalidMatchesError",
           "ReferenceModelError", "OptionsError", "OutputCapture", "VERIFY_OPTIONS", "make_options",
           "parse_option_args", "to_camera_mode", "create_empty_db", "import_images", "get_image_ids",
           "create_db_from_model", "check_pairs", "import_features",
           "read_pair_matches", "two_view_geometry", "import_matches", "write_colmap_pairs",
           "estimation_and_geometric_verification", "compute_epipolar_errors", "geometric_verification",
           "read_two_view_geometries"]

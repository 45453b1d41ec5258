"""Localize query images against a COLMAP model from hloc-layout features and matches (hloc's ``localize_sfm``).

``main(reference_sfm, queries, retrieval, features, matches, results, ...)`` keeps hloc's arguments and
semantics: the query keypoints get +0.5 (COLMAP pixels), each query keypoint is matched to the *distinct* 3-D
points of its database matches, the pose comes from PnP-RANSAC plus refinement (pycolmap by default, or PoseLib),
and without covisibility clustering a query whose PnP fails gets the pose of its top retrieved database image
(the "fallback"); with clustering it gets no pose. Output: hloc's results file (``write_poses``) and
``f"{results}_logs.pkl"`` with hloc's keys.

Differences from hloc, all deliberate:

* honest counts: "Localized N / M" counts real PnP poses only; a fallback pose is written (as hloc does) but
  counted as a failure, and logged separately;
* a reference model without 3-D points is an error before any query is tried (hloc "localizes" every query
  with the fallback);
* bad input does not stop the run: a query without retrieval pairs, missing from the features file, or whose
  retrieved images are all absent from the model is skipped; a retrieved image missing from the model, or a pair
  missing from the matches file (or with out-of-range indices), is dropped; each gets a warning naming it;
* a summary (returned, and written to ``f"{results}_summary.json"``) counts ``localized``, ``fallback``,
  ``failed`` and ``skipped`` queries, with per-query status, inliers, matches and seconds;
* RANSAC is seeded (``seed``), so two runs give the same poses; each PnP works on a copy of the query camera
  (the refined camera, e.g. with ``refinement.refine_focal_length``, is in the log's ``PnP_ret["camera"]``).
"""

from __future__ import annotations

import copy
import json
import logging
import pickle
import time
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np
from tqdm import tqdm

from ..errors import HDF5FileError, VMatcherError
from ..h5io import get_keypoints, get_matches, list_feature_names
from ..pairs import parse_retrieval
from ..sfm.compat import cam_from_world
from .estimators import DEFAULT_RANSAC_THRESH, check_estimator, check_options, estimate_absolute_pose
from .results import parse_query_list, write_poses

if TYPE_CHECKING:
    import pycolmap

logger = logging.getLogger(__name__)

Query = tuple[str, "pycolmap.Camera"]
STATUSES = ("localized", "fallback", "failed", "skipped")


class LocalizationError(VMatcherError):
    """The localization inputs cannot be used at all (no 3-D points, no queries, missing files)."""


def load_reference(reference_sfm: "Path | str | pycolmap.Reconstruction") -> "pycolmap.Reconstruction":
    """The reference model; a model without 3-D points is a :class:`LocalizationError`."""
    import pycolmap

    if isinstance(reference_sfm, pycolmap.Reconstruction):
        rec = reference_sfm
    else:
        path = Path(reference_sfm)
        if not (path / "images.bin").exists() and not (path / "images.txt").exists():
            raise LocalizationError(f"reference model not found: {path} has no images.bin / images.txt")
        rec = pycolmap.Reconstruction(str(path))
    if rec.num_points3D() == 0:
        raise LocalizationError(f"reference model {reference_sfm} has no 3-D points ({rec.num_reg_images()} "
                                "images): no query can be localized against it (was it triangulated?)")
    return rec


def do_covisibility_clustering(frame_ids: Sequence[int], reconstruction: "pycolmap.Reconstruction",
                               neighbours: Callable[[int], set[int]] | None = None) -> list[list[int]]:
    """hloc's clustering: connected components of ``frame_ids`` linked by shared 3-D points, largest first.

    ``neighbours(image_id)`` (default: computed from the tracks) gives the images sharing a point with one image.
    """
    if neighbours is None:
        neighbours = _Model(reconstruction).covisible
    clusters: list[list[int]] = []
    visited: set[int] = set()
    allowed = set(frame_ids)
    for frame_id in frame_ids:
        if frame_id in visited:
            continue
        clusters.append([])
        queue = {frame_id}
        while queue:
            exploration_frame = queue.pop()
            if exploration_frame in visited:
                continue
            visited.add(exploration_frame)
            clusters[-1].append(exploration_frame)
            queue |= (neighbours(exploration_frame) & allowed) - visited
    return sorted(clusters, key=len, reverse=True)


def merge_options(config: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``config`` with ``extra`` merged in key by key at every level, so a query's
    ``{"estimation": {"estimate_focal_length": True}}`` keeps the run's ``estimation.ransac.max_error``."""
    merged = copy.deepcopy(dict(config))
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_options(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def split_options(config: Mapping[str, Any], estimator: str) -> tuple[float, dict, dict]:
    """(RANSAC threshold, estimation options, refinement options) for ``estimator`` from hloc's ``config``.

    pycolmap: ``config["estimation"]`` / ``["refinement"]`` are ``AbsolutePose{Estimation,Refinement}Options``
    fields; the threshold is ``estimation.ransac.max_error``, else pycolmap's default (hloc's shallow merge).
    PoseLib: the same ``ransac.max_error`` becomes ``max_reproj_error``; other ``estimation`` keys are PoseLib
    ``ransac_opt`` keys and ``refinement`` keys ``bundle_opt`` keys (pycolmap-only keys are ignored, with a
    warning).
    """
    estimation = copy.deepcopy(dict(config.get("estimation") or {}))
    refinement = copy.deepcopy(dict(config.get("refinement") or {}))
    ransac = dict(estimation.get("ransac") or {})
    thresh = float(ransac.get("max_error", DEFAULT_RANSAC_THRESH))
    if estimator == "pycolmap":
        return thresh, estimation, refinement
    from .estimators import poselib_option_names

    ransac_keys, bundle_keys = poselib_option_names()
    est = {k: v for k, v in {**estimation, **ransac}.items() if k in ransac_keys}
    ref = {k: v for k, v in refinement.items() if k in bundle_keys}
    ignored = sorted({f"estimation.{k}" for k in estimation if k != "ransac" and k not in est}
                     | {f"estimation.ransac.{k}" for k in ransac if k != "max_error" and k not in est}
                     | {f"refinement.{k}" for k in refinement if k not in ref})
    if ignored:
        logger.warning("PoseLib has no options %s (pycolmap-only); they are ignored.", ", ".join(ignored))
    return thresh, est, ref


class _Model:
    """The reference model with cached per-image 3-D point ids (images are matched by many queries)."""

    def __init__(self, reconstruction: "pycolmap.Reconstruction"):
        self.rec = reconstruction
        self.name_to_id = {image.name: image_id for image_id, image in reconstruction.images.items()
                           if image.has_pose}  # unregistered images can neither match nor give a fallback
        self._point_ids: dict[int, np.ndarray] = {}
        self._covisible: dict[int, set[int]] = {}
        self._track_images: dict[int, tuple[int, ...]] | None = None

    def point3D_ids(self, image_id: int) -> np.ndarray:
        if image_id not in self._point_ids:
            image = self.rec.images[image_id]
            self._point_ids[image_id] = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D],
                                                 dtype=np.int64)
        return self._point_ids[image_id]

    def covisible(self, image_id: int) -> set[int]:
        """Images that observe a 3-D point seen by ``image_id`` (including itself)."""
        if image_id not in self._covisible:
            if self._track_images is None:
                self._track_images = {pid: tuple({e.image_id for e in p.track.elements})
                                      for pid, p in self.rec.points3D.items()}
            ids = self.point3D_ids(image_id)
            self._covisible[image_id] = {i for pid in np.unique(ids[ids >= 0]).tolist()
                                         for i in self._track_images[pid]}
        return self._covisible[image_id]


class QueryLocalizer:
    """hloc's ``QueryLocalizer``: a reference model and a PnP config (``{"estimation": ..., "refinement": ...}``).

    ``localize(points2D_all, points2D_idxs, points3D_id, query_camera)`` returns hloc's PnP result dict
    (``cam_from_world``, ``num_inliers``, ``inlier_mask``, with the refined ``camera``) or None. Beyond hloc:
    ``estimator`` ("pycolmap" or "poselib"), a RANSAC ``seed``, and :meth:`with_config` for one query's options.
    """

    def __init__(self, reconstruction: "pycolmap.Reconstruction | _Model", config: Mapping[str, Any] | None = None,
                 estimator: str = "pycolmap", seed: int = 0):
        check_estimator(estimator)
        self.model = reconstruction if isinstance(reconstruction, _Model) else _Model(reconstruction)
        self.reconstruction = self.model.rec
        self.config, self.estimator, self.seed = dict(config or {}), estimator, seed
        self.thresh, self.estimation, self.refinement = split_options(self.config, estimator)

    def with_config(self, extra: Mapping[str, Any]) -> "QueryLocalizer":
        """The same model with ``extra`` merged key by key over this config (:func:`merge_options`)."""
        return QueryLocalizer(self.model, merge_options(self.config, extra), self.estimator, self.seed)

    def localize(self, points2D_all: np.ndarray, points2D_idxs: Sequence[int], points3D_id: Sequence[int],
                 query_camera: "pycolmap.Camera") -> dict[str, Any] | None:
        if len(points3D_id) == 0:
            return None
        points3D = np.array([self.reconstruction.points3D[j].xyz for j in points3D_id], np.float64)
        camera = copy.deepcopy(query_camera)  # refinement may change it; the caller's camera stays as given
        est = estimate_absolute_pose(np.asarray(points2D_all, np.float64)[list(points2D_idxs)], points3D, camera,
                                     estimator=self.estimator, ransac_thresh=self.thresh,
                                     estimation_options=self.estimation, refinement_options=self.refinement,
                                     seed=self.seed)
        return None if est is None else {**est.as_hloc(), "camera": camera}


def pose_from_cluster(localizer: QueryLocalizer, qname: str, query_camera: "pycolmap.Camera", db_ids: Sequence[int],
                      features_path: Path, matches_path: Path,
                      problems: dict[str, list] | None = None) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """hloc's ``pose_from_cluster``: 2D-3D matches of ``qname`` to the images ``db_ids``, then
    ``localizer.localize``.

    Returns ``(PnP_ret or None, log)`` with hloc's log keys. A pair missing from the matches file, or whose
    indices do not fit the keypoints, is dropped with a warning and recorded in ``problems["missing_pairs"]``.
    """
    model = localizer.model
    kpq = get_keypoints(features_path, qname).astype(np.float64).reshape(-1, 2)
    kpq += 0.5  # COLMAP coordinates
    kp_idx_to_3D: dict[int, list[int]] = defaultdict(list)
    kp_idx_to_3D_to_db: dict[int, dict[int, list[int]]] = defaultdict(lambda: defaultdict(list))
    num_matches = 0
    for i, db_id in enumerate(db_ids):
        image = model.rec.images[db_id]
        if image.num_points3D == 0:
            logger.debug("No 3D points found for %s.", image.name)
            continue
        points3D_ids = model.point3D_ids(db_id)
        try:
            matches, _ = get_matches(matches_path, qname, image.name)
        except HDF5FileError:
            raise
        except (ValueError, KeyError) as err:
            logger.warning("Query %s: pair (%s, %s) is not in the matches file %s (%s); pair skipped.",
                           qname, qname, image.name, matches_path, str(err).strip())
            if problems is not None:
                problems["missing_pairs"].append([qname, image.name])
            continue
        if len(matches) and (matches[:, 0].max() >= len(kpq) or matches[:, 1].max() >= len(points3D_ids)):
            logger.warning("Query %s: pair (%s, %s) in %s has match indices beyond the keypoints (%d query, %d "
                           "database): features and matches from different runs? Pair skipped.", qname, qname,
                           image.name, matches_path, len(kpq), len(points3D_ids))
            if problems is not None:
                problems["invalid_pairs"].append([qname, image.name])
            continue
        matches = matches[points3D_ids[matches[:, 1]] != -1]
        num_matches += len(matches)
        for idx, m in matches:
            id_3D = int(points3D_ids[m])
            kp_idx_to_3D_to_db[int(idx)][id_3D].append(i)
            if id_3D not in kp_idx_to_3D[int(idx)]:  # avoid duplicate observations
                kp_idx_to_3D[int(idx)].append(id_3D)
    idxs = list(kp_idx_to_3D.keys())
    mkp_idxs = [i for i in idxs for _ in kp_idx_to_3D[i]]
    mp3d_ids = [j for i in idxs for j in kp_idx_to_3D[i]]
    ret = localizer.localize(kpq, mkp_idxs, mp3d_ids, query_camera)
    mkp_to_3D_to_db = [(j, kp_idx_to_3D_to_db[idx][j]) for idx in kp_idx_to_3D for j in kp_idx_to_3D[idx]]
    log = {
        "db": list(db_ids),
        "PnP_ret": ret,
        "keypoints_query": kpq[mkp_idxs],
        "points3D_ids": mp3d_ids,
        "points3D_xyz": None,  # not logged (file size), as hloc
        "num_matches": num_matches,
        "keypoint_index_to_db": (mkp_idxs, mkp_to_3D_to_db),
    }
    return ret, log


def _camera_entry(camera: "pycolmap.Camera") -> dict[str, Any]:
    return {"model": camera.model.name, "width": int(camera.width), "height": int(camera.height),
            "params": [float(p) for p in camera.params]}


def _queries(queries: "Path | str | Sequence[Query]") -> list[Query]:
    if isinstance(queries, (str, Path)):
        return parse_query_list(queries)
    queries = list(queries)
    if not queries:
        raise LocalizationError("no queries given")
    return queries


def main(reference_sfm: "Path | str | pycolmap.Reconstruction", queries: "Path | str | Sequence[Query]",
         retrieval: Path | str, features: Path | str, matches: Path | str, results: Path | str,
         ransac_thresh: float = 12, covisibility_clustering: bool = False, prepend_camera_name: bool = False,
         config: Mapping[str, Any] | None = None, estimator: str = "pycolmap", seed: int = 0,
         query_configs: Mapping[str, Mapping[str, Any]] | None = None, progress: bool = True) -> dict[str, Any]:
    """hloc ``localize_sfm.main``; ``queries`` is a query list with intrinsics (file or glob pattern) or a list of
    ``(name, pycolmap.Camera)``. Writes ``results``, ``f"{results}_logs.pkl"`` and ``f"{results}_summary.json"``;
    returns the summary (see the module docstring).

    ``query_configs`` (optional) maps a query name to config keys merged (key by key) over ``config`` for that query
    only (e.g. focal-length estimation for photos without EXIF).
    """
    t_start = time.perf_counter()
    check_estimator(estimator)
    features, matches, results = Path(features), Path(matches), Path(results)
    for what, path in (("retrieval", Path(retrieval)), ("features", features), ("matches", matches)):
        if not path.is_file():
            raise FileNotFoundError(f"{what} file not found: {path}")
    queries = _queries(queries)
    retrieval_dict = parse_retrieval(retrieval)
    logger.info("Reading the 3D model...")
    model = _Model(load_reference(reference_sfm))
    if ransac_thresh != DEFAULT_RANSAC_THRESH and config and "estimation" in config:
        logger.warning("config['estimation'] replaces ransac_thresh=%s entirely (hloc's shallow merge); set "
                       "config['estimation']['ransac']['max_error'] instead.", ransac_thresh)
    config = {"estimation": {"ransac": {"max_error": ransac_thresh}}, **(config or {})}
    localizer = QueryLocalizer(model, config, estimator, seed)
    thresh = localizer.thresh
    query_localizers = {q: localizer.with_config(c) for q, c in (query_configs or {}).items()}
    if estimator == "pycolmap":  # an unknown option is an error before any query is tried
        for loc in [localizer, *query_localizers.values()]:
            check_options(loc.estimation, loc.refinement)
    feature_names = set(list_feature_names(features))

    poses: dict[str, Any] = {}
    logs: dict[str, Any] = {"features": features, "matches": matches, "retrieval": retrieval, "loc": {}}
    per_query: dict[str, dict[str, Any]] = {}
    problems: dict[str, list] = {"missing_pairs": [], "invalid_pairs": [], "missing_from_model": []}
    logger.info("Starting localization...")
    for qname, qcam in tqdm(queries, disable=not progress, desc="localization"):
        t_query = time.perf_counter()
        entry: dict[str, Any] = {"status": "skipped", "reason": None, "num_inliers": 0, "num_matches": 0,
                                 "num_db": 0, "seconds": 0.0}
        per_query[qname] = entry
        if qname not in retrieval_dict:
            logger.warning("No images retrieved for query image %s. Skipping...", qname)
            entry["reason"] = "no retrieval pairs"
            continue
        db_names = retrieval_dict[qname]
        db_ids = []
        for n in db_names:
            if n not in model.name_to_id:
                logger.warning("Image %s was retrieved for query %s but is not a registered image of the "
                               "reference model; dropped.", n, qname)
                problems["missing_from_model"].append([qname, n])
                continue
            db_ids.append(model.name_to_id[n])
        entry["num_db"] = len(db_ids)
        if not db_ids:
            logger.warning("Query %s: none of its %d retrieved images is in the reference model. Skipping...",
                           qname, len(db_names))
            entry["reason"] = "no retrieved image in the model"
            continue
        if qname not in feature_names:
            logger.warning("Query %s has no keypoints in %s (was it matched?). Skipping...", qname, features)
            entry["reason"] = f"not in the features file {features.name}"
            continue

        def localize(ids, query_localizer=query_localizers.get(qname, localizer)):
            return pose_from_cluster(query_localizer, qname, qcam, ids, features, matches, problems)

        if covisibility_clustering:
            clusters = do_covisibility_clustering(db_ids, model.rec, model.covisible)
            best_inliers, best_cluster, logs_clusters = 0, None, []
            for i, cluster_ids in enumerate(clusters):
                ret, log = localize(cluster_ids)
                if ret is not None and ret["num_inliers"] > best_inliers:
                    best_cluster, best_inliers = i, ret["num_inliers"]
                logs_clusters.append(log)
            entry["num_matches"] = max((log["num_matches"] for log in logs_clusters), default=0)
            if best_cluster is not None:
                ret = logs_clusters[best_cluster]["PnP_ret"]
                poses[qname] = ret["cam_from_world"]
                entry.update(status="localized", num_inliers=int(ret["num_inliers"]),
                             num_matches=logs_clusters[best_cluster]["num_matches"],
                             camera=_camera_entry(ret["camera"]))
            else:
                logger.warning("Query %s: PnP failed in all %d covisibility clusters; no pose.", qname,
                               len(clusters))
                entry.update(status="failed", reason="PnP failed in every cluster")
            logs["loc"][qname] = {"db": db_ids, "best_cluster": best_cluster, "log_clusters": logs_clusters,
                                  "covisibility_clustering": covisibility_clustering}
        else:
            ret, log = localize(db_ids)
            entry["num_matches"] = log["num_matches"]
            if ret is not None:
                poses[qname] = ret["cam_from_world"]
                entry.update(status="localized", num_inliers=int(ret["num_inliers"]),
                             camera=_camera_entry(ret["camera"]))
            else:
                closest = model.rec.images[db_ids[0]]
                poses[qname] = cam_from_world(closest)
                logger.warning("Query %s: PnP failed (%d 2D-3D matches); writing the pose of its top retrieved "
                               "image %s (fallback, counted as a failure).", qname, len(log["points3D_ids"]),
                               closest.name)
                entry.update(status="fallback", reason=f"PnP failed ({len(log['points3D_ids'])} 2D-3D matches); "
                                                       f"pose of {closest.name}")
            log["covisibility_clustering"] = covisibility_clustering
            logs["loc"][qname] = log
        entry["seconds"] = round(time.perf_counter() - t_query, 4)

    counts = {s: sum(e["status"] == s for e in per_query.values()) for s in STATUSES}
    logger.info("Localized %d / %d images.", counts["localized"], len(queries))
    if counts["fallback"]:
        logger.info("%d queries failed PnP and got the pose of their top retrieved image (fallback).",
                    counts["fallback"])
    if counts["failed"] or counts["skipped"]:
        logger.info("%d queries failed without a pose, %d were skipped.", counts["failed"], counts["skipped"])
    logger.info("Writing poses to %s...", results)
    write_poses(poses, results, prepend_camera_name)
    logs_path = Path(f"{results}_logs.pkl")
    logger.info("Writing logs to %s...", logs_path)
    with open(logs_path, "wb") as fd:
        pickle.dump(logs, fd)
    summary = {
        "num_queries": len(queries), **counts,
        "num_poses_written": len(poses),
        "estimator": estimator, "ransac_thresh": thresh, "covisibility_clustering": covisibility_clustering,
        "seed": seed, "reference_sfm": str(reference_sfm) if isinstance(reference_sfm, (str, Path)) else None,
        "results": str(results), "logs": str(logs_path), **problems,
        "queries": per_query, "seconds": round(time.perf_counter() - t_start, 3),
    }
    summary_path = Path(f"{results}_summary.json")
    summary["summary"] = str(summary_path)
    summary_path.write_text(json.dumps(summary, indent=2))
    logger.info("Done!")
    return summary


__all__ = ["main", "QueryLocalizer", "pose_from_cluster", "do_covisibility_clustering", "load_reference",
           "merge_options", "split_options", "LocalizationError", "STATUSES"]

"""Localization against InLoc's database cutouts (hloc's ``localize_inloc``), with PoseLib or pycolmap.

Per query (the keys of the retrieval file, in file order): the 2-D matches to each retrieved cutout are lifted to
3-D with the cutout's scan (``<cutout>.jpg.mat``, ``XYZcut``: H x W x 3 scan-frame XYZ, NaN where empty),
interpolated at the database keypoints, moved to the world frame with the scan's alignment
(``database/alignments/<floor>/transformations/<building>_trans_<scan>.txt``, lines 8-11: ``P_after_GICP``),
and the query pose is estimated from all of them at once with InLoc's fixed iPhone 7 camera.

Same values as hloc for valid input: camera SIMPLE_PINHOLE f = 4032 * 28 / 36 = 3136 px, principal point at
(w / 2, h / 2) of the query read with ``cv2.imread``; query keypoints without hloc's +0.5 COLMAP shift; bilinear
``grid_sample`` (align_corners) then nearest where bilinear hits NaN; the exact pair key
``names_to_pair(query, cutout)``; ``skip_matches`` drops cutouts with fewer matches; RANSAC threshold 48 px.

Where hloc stops with an exception, this module warns (naming the query, file or pair) and goes on with the other
cutouts and queries: a scan file that is missing or has no ``XYZcut``, a missing or malformed alignment file, a
pair or image missing from the HDF5 files, database keypoints on or outside the scan border (they are dropped),
a query whose every cutout was dropped, a failed PnP. The returned summary (also ``<results>_summary.json``)
counts localized / failed / skipped queries and each kind of problem, with inliers and seconds per query.
Failed and skipped queries get no line in the results file (hloc: no fallback pose on InLoc).

>>> from vmatcher_hloc.localization import localize_inloc
>>> summary = localize_inloc.main(dataset, pairs, features, matches, results, skip_matches=20)
"""

from __future__ import annotations

import json
import logging
import pickle
import time
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..errors import VMatcherError
from ..h5io import names_to_pair, open_h5
from ..pairs import parse_retrieval
from .estimators import check_estimator, estimate_absolute_pose
from .results import write_poses

if TYPE_CHECKING:
    import pycolmap

logger = logging.getLogger(__name__)

#: InLoc's query camera: iPhone 7, 28 mm-equivalent lens on a 36 mm-wide frame, 4032 px wide (hloc hard-codes it)
FOCAL_LENGTH = 4032.0 * 28.0 / 36.0
DEFAULT_RANSAC_THRESH = 48.0
#: scans kept in memory (queries retrieved in sequence often share cutouts); a real InLoc scan is ~46 MB
SCAN_CACHE_SIZE = 4
#: summary counters of the problems met (each also logged as a warning naming its item)
PROBLEMS = ("unreadable_queries", "missing_features", "missing_pairs", "bad_scans", "bad_alignments",
            "border_keypoints")


class InLocError(VMatcherError):
    """A whole-run input problem: a missing retrieval, features or matches file, or an empty retrieval."""


class _Dropped(Exception):
    """One cutout of one query cannot be used (the message names it); the run goes on."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def inloc_camera(width: int, height: int) -> "pycolmap.Camera":
    """hloc's InLoc query camera: SIMPLE_PINHOLE, f = 3136 px, principal point (w / 2, h / 2)."""
    import pycolmap

    return pycolmap.Camera(model="SIMPLE_PINHOLE", width=int(width), height=int(height),
                           params=[FOCAL_LENGTH, 0.5 * width, 0.5 * height])


def interpolate_scan(scan: np.ndarray, kp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """XYZ of ``scan`` (H, W, 3) at keypoints ``kp`` (N, 2; hloc pixels, centres at integers), as hloc computes it.

    Bilinear ``grid_sample`` (align_corners=True), nearest where bilinear gave NaN. Returns ``(xyz (N, 3) float64,
    valid (N,), inside (N,))``: ``inside`` is hloc's precondition (0 < x < W - 1 and 0 < y < H - 1; hloc asserts it
    for every keypoint), ``valid`` = inside and no NaN component. Points not inside get NaN.
    """
    h, w = scan.shape[:2]
    kp = np.asarray(kp).reshape(-1, 2)
    kpn = kp / np.array([[w - 1, h - 1]]) * 2 - 1
    inside = np.all((kpn > -1) & (kpn < 1), axis=1)
    xyz = np.full((len(kp), 3), np.nan)
    if inside.any():
        grid_sample = torch.nn.functional.grid_sample
        # float64 as MATLAB writes XYZcut (hloc's grid_sample needs scan and grid of one dtype)
        s = torch.from_numpy(np.asarray(scan, dtype=np.float64)).permute(2, 0, 1)[None]
        g = torch.from_numpy(np.ascontiguousarray(kpn[inside], dtype=np.float64))[None, None]
        lin = grid_sample(s, g, align_corners=True, mode="bilinear")[0, :, 0]
        nn = grid_sample(s, g, align_corners=True, mode="nearest")[0, :, 0]
        xyz[inside] = torch.where(torch.isnan(lin), nn, lin).T.numpy()
    valid = inside & ~np.isnan(xyz).any(axis=1)
    return xyz, valid, inside


def alignment_path(dataset_dir: Path, cutout: str) -> Path:
    """``database/alignments/<floor>/transformations/<building>_trans_<scan>.txt`` of a cutout name
    ``.../<floor>/<scan>/<building>_cutout_...jpg`` (floor, scan: the last two folders; building: 3 letters)."""
    parts = cutout.split("/")
    if len(parts) < 3:
        raise _Dropped("bad_alignments", f"cutout name {cutout!r} is not .../<floor>/<scan id>/<image>: no "
                                         "alignment file can be derived from it")
    floor, scan_id, image = parts[-3], parts[-2], parts[-1]
    return Path(dataset_dir, "database/alignments", floor, f"transformations/{image[:3]}_trans_{scan_id}.txt")


def read_alignment(path: Path) -> np.ndarray:
    """The 4 x 4 scan -> world matrix ``P_after_GICP``: lines 8-11 of an InLoc/WUSTL alignment file (the block
    after ``After general icp:``; lines 2-5 hold the matrix before GICP)."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as err:
        raise _Dropped("bad_alignments", f"alignment file {path} cannot be read ({err.strerror or err})") from None
    try:
        P = np.array([[float(v) for v in lines[i].split()] for i in range(7, 11)])
    except (IndexError, ValueError):
        P = None
    if P is None or P.shape != (4, 4) or not np.isfinite(P).all():
        raise _Dropped("bad_alignments", f"alignment file {path}: lines 8-11 are not a 4 x 4 matrix "
                                         "(expected the P_after_GICP block)")
    return P


def read_scan(path: Path) -> np.ndarray:
    """``XYZcut`` (H, W, 3) float64 from a cutout's ``.mat`` file."""
    from scipy.io import loadmat

    try:
        data = loadmat(str(path), variable_names=["XYZcut"])
    except FileNotFoundError:
        raise _Dropped("bad_scans", f"scan file {path} not found") from None
    except Exception as err:  # scipy raises a variety of errors for damaged or unsupported files
        raise _Dropped("bad_scans", f"scan file {path} cannot be read ({type(err).__name__}: {err})") from None
    if "XYZcut" not in data:
        raise _Dropped("bad_scans", f"scan file {path} has no XYZcut variable")
    scan = np.asarray(data["XYZcut"])
    if scan.ndim != 3 or scan.shape[2] != 3 or min(scan.shape[:2]) < 2 or not np.issubdtype(scan.dtype, np.number):
        raise _Dropped("bad_scans", f"scan file {path}: XYZcut has shape {scan.shape} {scan.dtype}, "
                                    "expected H x W x 3 numbers")
    return scan.astype(np.float64, copy=False)


class _Scans:
    """A small LRU of scans and a memo of alignments (a bad file is re-reported for each query using it)."""

    def __init__(self, dataset_dir: Path, size: int = SCAN_CACHE_SIZE):
        self.dataset_dir, self.size = dataset_dir, size
        self.scans: OrderedDict[str, np.ndarray] = OrderedDict()
        self.alignments: dict[Path, np.ndarray] = {}

    def scan(self, cutout: str) -> np.ndarray:
        if cutout in self.scans:
            self.scans.move_to_end(cutout)
            return self.scans[cutout]
        scan = read_scan(Path(self.dataset_dir, cutout + ".mat"))
        self.scans[cutout] = scan
        if len(self.scans) > self.size:
            self.scans.popitem(last=False)
        return scan

    def pose(self, cutout: str) -> np.ndarray:
        path = alignment_path(self.dataset_dir, cutout)
        if path not in self.alignments:
            self.alignments[path] = read_alignment(path)
        return self.alignments[path]


def _keypoints(feature_file: h5py.File, name: str, path: Path) -> np.ndarray:
    try:
        return feature_file[name]["keypoints"].__array__().reshape(-1, 2)
    except KeyError:
        raise _Dropped("missing_features", f"image {name!r} has no keypoints in {path}") from None


def _matches(match_file: h5py.File, q: str, r: str, path: Path, num_q: int, num_r: int) -> np.ndarray:
    pair = names_to_pair(q, r)  # the exact key only, as hloc (no reversed or legacy lookup)
    try:
        m = match_file[pair]["matches0"].__array__()
    except KeyError:
        raise _Dropped("missing_pairs", f"pair {pair!r} ({q}, {r}) has no matches0 in {path}") from None
    m = np.asarray(m).reshape(-1)
    if len(m) > num_q or (len(m) and m.max() >= num_r):
        raise _Dropped("missing_pairs", f"pair {pair!r} in {path}: matches0 (length {len(m)}, max {m.max()}) does "
                                        f"not fit the keypoints ({num_q} query, {num_r} database)")
    return m


def pose_from_cluster(dataset_dir: Path, q: str, retrieved: list[str], feature_file: h5py.File,
                      match_file: h5py.File, skip: int | None = None, estimator: str = "pycolmap",
                      ransac_thresh: float = DEFAULT_RANSAC_THRESH, seed: int = 0,
                      scans: _Scans | None = None, files: tuple[Path, Path] = (Path("features"), Path("matches")),
                      ) -> tuple[dict | None, dict[str, Any]]:
    """hloc's ``pose_from_cluster`` for one query: ``(PnP_ret or None, log)``, ``log`` with hloc's keys (``db``,
    ``PnP_ret``, ``keypoints_query``, ``keypoints_db``, ``3d_points``, ``indices_db``, ``num_matches``) plus
    ``status`` ("localized" | "failed" | "skipped"), ``problems`` (kind -> count) and ``warnings``."""
    scans = scans or _Scans(dataset_dir)
    feature_path, match_path = files
    problems = dict.fromkeys(PROBLEMS, 0)
    warnings: list[str] = []

    def warn(kind: str, message: str, count: int = 1) -> None:
        problems[kind] += count
        warnings.append(message)
        logger.warning("Query %s: %s", q, message)

    log: dict[str, Any] = {"db": retrieved, "PnP_ret": None, "keypoints_query": np.zeros((0, 2)),
                           "keypoints_db": np.zeros((0, 2)), "3d_points": np.zeros((0, 3)),
                           "indices_db": np.zeros((0,), dtype=int), "num_matches": 0}
    image = cv2.imread(str(Path(dataset_dir, q)))  # default flags: EXIF orientation applied (hloc)
    if image is None:
        warn("unreadable_queries", f"query image {Path(dataset_dir, q)} is missing or unreadable")
        return None, {**log, "status": "skipped", "problems": problems, "warnings": warnings, "num_skipped_db": 0}
    height, width = image.shape[:2]
    try:
        kpq = _keypoints(feature_file, q, feature_path)
    except _Dropped as err:
        warn(err.kind, str(err))
        return None, {**log, "status": "skipped", "problems": problems, "warnings": warnings, "num_skipped_db": 0}

    all_mkpq, all_mkpr, all_mkp3d, all_indices = [], [], [], []
    border: list[tuple[str, int]] = []  # (pair, keypoints dropped)
    num_matches = num_skipped = 0
    for i, r in enumerate(retrieved):
        try:
            kpr = _keypoints(feature_file, r, feature_path)
            m = _matches(match_file, q, r, match_path, len(kpq), len(kpr))
            v = m > -1
            if skip and np.count_nonzero(v) < skip:
                num_skipped += 1
                continue
            # matches0 stops after the last matched query keypoint (hloc's writer); hloc indexes kpq[v] directly
            mkpq, mkpr = kpq[:len(m)][v], kpr[m[v]]
            num_matches += len(mkpq)
            scan = scans.scan(r)
            Tr = scans.pose(r)
        except _Dropped as err:
            warn(err.kind, str(err))
            continue
        mkp3d, valid, inside = interpolate_scan(scan, mkpr)
        if not inside.all():
            border.append((names_to_pair(q, r), int((~inside).sum())))
        mkp3d = (Tr[:3, :3] @ mkp3d.T + Tr[:3, -1:]).T
        all_mkpq.append(mkpq[valid])
        all_mkpr.append(mkpr[valid])
        all_mkp3d.append(mkp3d[valid])
        all_indices.append(np.full(np.count_nonzero(valid), i))

    if border:  # quantized dense keypoints reach -0.5 and w - 0.5: common, so one line per query
        n_out = sum(n for _, n in border)
        shown = ", ".join(f"{p!r} ({n})" for p, n in border[:3]) + (f" and {len(border) - 3} more" if len(border) > 3
                                                                      else "")
        warn("border_keypoints", f"dropped {n_out} database keypoints on or outside the scan border (hloc requires "
                                 f"0 < x < W - 1 and 0 < y < H - 1) in pairs {shown}", n_out)
    log["num_matches"] = num_matches
    extra = {"problems": problems, "warnings": warnings, "num_skipped_db": num_skipped}
    if not all_mkpq:
        why = (f"all {len(retrieved)} retrieved cutouts were dropped" if retrieved else "no retrieved cutouts")
        if num_skipped:
            why += f" ({num_skipped} with fewer than skip_matches={skip} matches)"
        warnings.append(why)
        logger.warning("Query %s: not localized, %s.", q, why)
        return None, {**log, "status": "skipped", **extra}
    log["keypoints_query"] = mkpq = np.concatenate(all_mkpq, 0)
    log["keypoints_db"] = np.concatenate(all_mkpr, 0)
    log["3d_points"] = mkp3d = np.concatenate(all_mkp3d, 0)
    log["indices_db"] = np.concatenate(all_indices, 0)

    cfg = {"model": "SIMPLE_PINHOLE", "width": width, "height": height,
           "params": [FOCAL_LENGTH, 0.5 * width, 0.5 * height]}
    camera = inloc_camera(width, height)
    # hloc's keypoints as they are (no +0.5, unlike localize_sfm) with the principal point at (w/2, h/2): upstream
    est = estimate_absolute_pose(mkpq, mkp3d, camera, estimator=estimator, ransac_thresh=ransac_thresh, seed=seed)
    if est is None:
        why = f"PnP ({estimator}) found no pose from {len(mkpq)} 2D-3D correspondences"
        warnings.append(why)
        logger.warning("Query %s: not localized, %s.", q, why)
        return None, {**log, "status": "failed", **extra}
    ret = {**est.as_hloc(), "cfg": cfg, "camera": camera}
    log["PnP_ret"] = ret
    return ret, {**log, "status": "localized", **extra}


def main(dataset_dir: str | Path, retrieval: str | Path, features: str | Path, matches: str | Path,
         results: str | Path, skip_matches: int | None = None, estimator: str = "pycolmap",
         ransac_thresh: float = DEFAULT_RANSAC_THRESH, seed: int = 0, progress: bool = True) -> dict[str, Any]:
    """hloc's ``localize_inloc.main``: write the results file, ``<results>_logs.pkl`` (hloc's keys) and
    ``<results>_summary.json``; returns the summary.

    ``estimator``: "pycolmap" (default, hloc's) or "poselib" (what the VMatcher paper used on InLoc, and the
    default of ``pipelines/inloc.py``); both seeded with ``seed``, so a rerun gives the same poses.
    ``ransac_thresh`` in pixels (hloc: 48).
    """
    t_start = time.perf_counter()
    check_estimator(estimator)
    dataset_dir, retrieval, features, matches, results = map(Path, (dataset_dir, retrieval, features, matches,
                                                                    results))
    for what, path in (("retrieval", retrieval), ("features", features), ("matches", matches)):
        if not path.is_file():
            raise InLocError(f"{what} file not found: {path}")
    if not dataset_dir.is_dir():
        raise InLocError(f"dataset folder not found: {dataset_dir}")
    retrieval_dict = parse_retrieval(retrieval)
    if not retrieval_dict:
        raise InLocError(f"retrieval file {retrieval} has no pairs")
    queries = list(retrieval_dict.keys())

    poses: dict[str, Any] = {}
    logs: dict[str, Any] = {"features": features, "matches": matches, "retrieval": retrieval, "loc": {}}
    per_query: dict[str, dict[str, Any]] = {}
    problems = dict.fromkeys(PROBLEMS, 0)
    scans = _Scans(dataset_dir)
    logger.info("Starting localization of %d queries (%s, RANSAC threshold %s px)...", len(queries), estimator,
                ransac_thresh)
    with open_h5(features) as feature_file, open_h5(matches) as match_file:
        for q in tqdm(queries, disable=not progress, desc="localization"):
            t0 = time.perf_counter()
            ret, log = pose_from_cluster(dataset_dir, q, retrieval_dict[q], feature_file, match_file, skip_matches,
                                         estimator, ransac_thresh, seed, scans, (features, matches))
            if ret is not None:
                poses[q] = ret["cam_from_world"]
            status, q_problems, warnings = log.pop("status"), log.pop("problems"), log.pop("warnings")
            num_skipped = log.pop("num_skipped_db")
            logs["loc"][q] = log
            for kind, n in q_problems.items():
                problems[kind] += n
            per_query[q] = {"status": status, "num_inliers": int(ret["num_inliers"]) if ret else 0,
                            "num_points": len(log["3d_points"]), "num_matches": int(log["num_matches"]),
                            "num_db": len(retrieval_dict[q]), "num_db_skipped": num_skipped,
                            "seconds": round(time.perf_counter() - t0, 4),
                            "problems": {k: n for k, n in q_problems.items() if n}, "warnings": warnings}

    counts = {s: sum(v["status"] == s for v in per_query.values()) for s in ("localized", "failed", "skipped")}
    logger.info("Localized %d / %d queries (%d failed, %d skipped).", counts["localized"], len(queries),
                counts["failed"], counts["skipped"])
    logger.info("Writing poses to %s...", results)
    write_poses(poses, results, prepend_camera_name=False)
    logs_path = f"{results}_logs.pkl"
    logger.info("Writing logs to %s...", logs_path)
    with open(logs_path, "wb") as f:
        pickle.dump(logs, f)
    seconds = time.perf_counter() - t_start
    summary = {"results": str(results), "estimator": estimator, "ransac_thresh": float(ransac_thresh),
               "skip_matches": skip_matches, "seed": seed, "total": len(queries), **counts,
               "problems": problems, "seconds": round(seconds, 3),
               "seconds_per_query": round(seconds / len(queries), 4), "queries": per_query}
    Path(f"{results}_summary.json").write_text(json.dumps(summary, indent=1))
    logger.info("Done!")
    return summary


__all__ = ["main", "pose_from_cluster", "interpolate_scan", "read_alignment", "read_scan", "alignment_path",
           "inloc_camera", "InLocError", "FOCAL_LENGTH", "DEFAULT_RANSAC_THRESH", "PROBLEMS"]

"""New photos -> camera poses in a model made by ``vmatcher-hloc map`` (what ``vmatcher-hloc localize`` runs).

``localize_images(model, images, queries, outputs, ...)``:

1. the map: ``model`` is the map's ``sfm`` folder; its ``summary.json`` names the features file and the dense
   conf used for mapping (both reused: the map's keypoints are the reference the 3-D points refer to);
2. queries: a query list with intrinsics (``name MODEL W H params...``, names relative to ``images``), or a
   folder of photos (cameras from EXIF with ``pycolmap.infer_camera_from_image``; the focal length is then
   refined by the pose refinement, and estimated by RANSAC when the photo has no EXIF focal length). A folder
   outside ``images`` is reached through a folder of symbolic links in ``outputs`` (names ``<folder>/<file>``);
3. pairs: a retrieval file (``query db`` per line), ``"exhaustive"`` (every registered map image), or
   ``"retrieval:K"`` (the K most similar map images by the network's own global descriptors,
   :mod:`vmatcher_hloc.retrieval`); the default is ``retrieval:10``, which is exhaustive for maps of up to 10
   images;
4. dense matching of the query pairs with the map's keypoints fixed (``features_ref`` = the map's features,
   ``max_kps=None``: hloc's localization pass, queries keep raw refined keypoints and database matches snap to
   the map's keypoints within ``max_error``); the map's files are never modified;
5. :func:`vmatcher_hloc.localization.localize_sfm.main`.

Outputs (``outputs/``): the pairs file, ``feats-localization.h5`` (query keypoints), the query matches file,
``results.txt`` (hloc's results format) with ``results.txt_logs.pkl`` / ``results.txt_summary.json``, and
``summary.json`` (per query: status, inliers, matches, seconds, camera; the time of each stage).
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from ..h5io import get_keypoints, list_feature_names
from ..images import list_images
from .localize_sfm import LocalizationError, load_reference
from .localize_sfm import main as localize_sfm
from .pipeline_steps import read_stamp, stale_reason, write_stamp
from .results import parse_query_list

if TYPE_CHECKING:
    import pycolmap

logger = logging.getLogger(__name__)

#: default number of map images retrieved per query
DEFAULT_NUM_RETRIEVED = 10
#: the stamp (pipeline_steps) of the query matching: the map's features file and the conf it ran with
QUERY_MATCHING = "query_matching"
LINKED_IMAGES = "image_root"


class MapError(LocalizationError):
    """The map folder lacks what localization needs (model, features file, conf), or they disagree."""


def _resolve(path: str | Path, sfm_dir: Path) -> Path | None:
    """A path recorded in the map's summary: as written, else next to the map (the map folder was moved)."""
    path = Path(path)
    for candidate in (path, sfm_dir.parent / path.name, sfm_dir / path.name):
        if candidate.is_file():
            return candidate
    return None


def read_map(model: str | Path, features: str | Path | None = None
             ) -> tuple["pycolmap.Reconstruction", Path, dict[str, Any] | None]:
    """(reconstruction, map features file, map conf or None) of a ``vmatcher-hloc map`` output's ``sfm`` folder.

    The features file must hold every registered image with exactly its number of 2-D points (else the model's
    3-D point ids would not refer to these keypoints).
    """
    sfm_dir = Path(model)
    rec = load_reference(sfm_dir)
    summary_path = sfm_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    if features is not None:
        feats = Path(features)
        if not feats.is_file():
            raise MapError(f"features file not found: {feats}")
    elif "features" in summary:
        feats = _resolve(summary["features"], sfm_dir)
        if feats is None:
            raise MapError(f"the map's features file {summary['features']} (from {summary_path}) is missing; "
                           "pass the features file of the map explicitly")
    else:
        raise MapError(f"{sfm_dir} has no summary.json naming its features file (not made by vmatcher-hloc map?); "
                       "pass the map's features file explicitly")
    stored = set(list_feature_names(feats))
    for image in rec.images.values():
        if not image.has_pose:
            continue
        if image.name not in stored:
            raise MapError(f"map image {image.name} has no keypoints in {feats}: not the features file of {sfm_dir}")
        n = len(get_keypoints(feats, image.name).reshape(-1, 2))
        if n != image.num_points2D():
            raise MapError(f"map image {image.name}: {n} keypoints in {feats} but {image.num_points2D()} 2-D points "
                           f"in {sfm_dir}: the features file does not belong to this model")
    return rec, feats, summary.get("conf")


def load_conf(conf: str | Path | Mapping[str, Any] | None, map_conf: Mapping[str, Any] | None) -> dict[str, Any]:
    """The dense conf: a name, a JSON file, a dict, or (None) the map's own conf, else ``vmatcher``."""
    from ..matching import get_conf

    if conf is None:
        return json.loads(json.dumps(map_conf)) if map_conf else get_conf("vmatcher")
    if isinstance(conf, Mapping):
        return json.loads(json.dumps(conf))
    if str(conf).endswith(".json"):
        path = Path(conf)
        if not path.is_file():
            raise FileNotFoundError(f"conf file not found: {path}")
        return json.loads(path.read_text())
    return get_conf(str(conf))


def _image_root(images: Path, query_dir: Path, outputs: Path) -> tuple[Path, str]:
    """(image root holding the map images and the queries, prefix of the query names in it)."""
    images, query_dir = images.resolve(), query_dir.resolve()
    if query_dir == images or images in query_dir.parents:
        prefix = query_dir.relative_to(images).as_posix()
        return images, "" if prefix == "." else prefix + "/"
    root = outputs / LINKED_IMAGES
    root.mkdir(parents=True, exist_ok=True)
    for entry in sorted(images.iterdir()):
        if entry.name == query_dir.name:
            raise LocalizationError(f"the query folder's name {query_dir.name!r} is also an entry of {images}; "
                                "rename the query folder")
        _link(root / entry.name, entry)
    _link(root / query_dir.name, query_dir)
    return root, query_dir.name + "/"


def _link(link: Path, target: Path) -> None:
    if link.is_symlink() and Path(os.readlink(link)) == target:
        return
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target, target_is_directory=target.is_dir())


def folder_queries(image_root: Path, names: Sequence[str], estimator: str = "pycolmap"
                   ) -> tuple[list[tuple[str, "pycolmap.Camera"]], dict[str, dict[str, Any]]]:
    """Cameras of query photos from EXIF, and per-query PnP options for pycolmap: focal refinement always (as
    hloc's demo), focal estimation by RANSAC where the photo has no EXIF focal length (the guess is 1.2 x the long
    side). PoseLib keeps the cameras fixed."""
    import pycolmap

    queries, configs, guessed = [], {}, []
    for name in names:
        camera = pycolmap.infer_camera_from_image(str(image_root / name))
        queries.append((name, camera))
        if not camera.has_prior_focal_length:
            guessed.append(name)
        if estimator != "pycolmap":
            continue
        cfg: dict[str, Any] = {"refinement": {"refine_focal_length": True, "refine_extra_params": True}}
        if not camera.has_prior_focal_length:
            cfg["estimation"] = {"estimate_focal_length": True}
        configs[name] = cfg
    if guessed:
        what = "estimating it" if estimator == "pycolmap" else \
            "PoseLib keeps the guess (1.2 x the long side) fixed; --estimator pycolmap estimates it"
        logger.warning("%d query photos have no EXIF focal length (e.g. %s): %s.", len(guessed), guessed[0], what)
    return queries, configs


def make_query_pairs(spec: str | Path | None, query_names: Sequence[str], db_names: Sequence[str],
                     image_root: Path, outputs: Path, conf: Mapping[str, Any]) -> Path:
    """The query -> map pairs file for ``spec`` (retrieval file, ``exhaustive`` or ``retrieval:K``)."""
    from ..pairs import parse_retrieval, write_pairs

    spec = f"retrieval:{DEFAULT_NUM_RETRIEVED}" if spec is None else str(spec)
    kind, _, number = spec.partition(":")
    if kind not in ("exhaustive", "retrieval"):
        path = Path(spec)
        if not path.is_file():
            raise LocalizationError(f"pairs {spec!r}: not 'exhaustive', 'retrieval:K' or an existing retrieval file")
        retrieval = parse_retrieval(path)
        unknown = sorted(set(retrieval) - set(query_names))
        if unknown:
            logger.warning("%s lists %d images that are not queries, e.g. %s; their pairs are ignored.", path,
                           len(unknown), unknown[:3])
        missing = [q for q in query_names if q not in retrieval]
        if missing:
            logger.warning("%d queries have no pairs in %s, e.g. %s; they will be skipped.", len(missing), path,
                           missing[:3])
        known = set(db_names)
        pairs = [(q, r) for q in query_names for r in retrieval.get(q, [])]
        outside = sorted({r for _, r in pairs if r not in known})
        if outside:
            logger.warning("%s names %d images that are not registered in the map, e.g. %s; their pairs are "
                           "dropped.", path, len(outside), outside[:3])
        out = outputs / f"pairs-query-{path.stem}.txt"
        write_pairs([(q, r) for q, r in pairs if r in known], out)
        return out
    if kind == "exhaustive" and number:
        raise LocalizationError(f"pairs {spec!r}: 'exhaustive' takes no number")
    if kind == "retrieval" and (not number.isdigit() or int(number) < 1):
        raise LocalizationError(f"pairs {spec!r}: write retrieval:K with K >= 1")
    if kind == "exhaustive" or int(number) >= len(db_names):
        path = outputs / "pairs-query-exhaustive.txt"
        write_pairs([(q, r) for q in query_names for r in db_names], path)
        return path
    from ..retrieval import compute_global_descriptors
    from ..pairs import pairs_from_retrieval
    from ..api import load_model

    model = conf["model"]
    if model.get("name", "vmatcher") != "vmatcher":
        raise LocalizationError(f"built-in retrieval needs the VMatcher network, not the matcher {model['name']!r}; "
                            "pass a retrieval file or pairs='exhaustive'")
    matcher = load_model(model["variant"], model["weights"], device=model.get("device", "auto"),
                         precision=model.get("precision", "auto"))
    descriptors = outputs / "global-descriptors-vmatcher.h5"
    compute_global_descriptors(matcher, image_root, [*db_names, *query_names], descriptors)
    path = outputs / f"pairs-query-retrieval{number}.txt"
    pairs_from_retrieval(descriptors, path, int(number), query_list=list(query_names), db_list=list(db_names))
    return path


def localize_images(model: str | Path, images: str | Path, queries: str | Path, outputs: str | Path,
                    pairs: str | Path | None = None, conf: str | Path | Mapping[str, Any] | None = None,
                    variant: str | None = None, weights: str | None = None, resize_max: int | None = None,
                    estimator: str = "pycolmap", ransac_thresh: float = 12.0,
                    covisibility_clustering: bool = False, features: str | Path | None = None, seed: int = 0,
                    rotations: Sequence[float] | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Localize the photos ``queries`` (a folder, or a query list with intrinsics) in the map ``model``
    (``<map outputs>/sfm``; its images under ``images``); returns the summary (also ``outputs/summary.json``).

    ``pairs``: a retrieval file, ``"exhaustive"`` or ``"retrieval:K"`` (default ``retrieval:10``). ``conf``: a
    dense conf name, a JSON file or a dict (default: the map's); ``variant`` / ``weights`` / ``resize_max``
    override it, and ``rotations`` (e.g. ``[0, 90, 180, 270]``) turns on the matcher's rotation search.
    ``features``: the map's features file when its ``summary.json`` cannot say.
    """
    from ..matching import main as match_dense
    from ..pairs import parse_pairs

    t_start = time.perf_counter()
    stages: dict[str, float] = {}
    images, queries, outputs = Path(images), Path(queries), Path(outputs)
    if not images.is_dir():
        raise FileNotFoundError(f"image folder not found: {images}")
    outputs.mkdir(parents=True, exist_ok=True)
    rec, map_features, map_conf = read_map(model, features)
    conf = load_conf(conf, map_conf)
    for key, value in (("variant", variant), ("weights", weights), ("rotations", rotations)):
        if value is not None:
            conf["model"][key] = value
    if resize_max is not None:
        conf["preprocessing"]["resize_max"] = resize_max
    db_names = sorted(image.name for image in rec.images.values() if image.has_pose)

    query_configs: dict[str, dict[str, Any]] = {}
    if queries.is_dir():
        image_root, prefix = _image_root(images, queries, outputs)
        names, skipped = list_images(queries)
        if skipped:
            logger.warning("Skipping %d files that are not images in %s: %s", len(skipped), queries,
                           ", ".join(skipped[:10]))
        names = [prefix + n for n in names if prefix + n not in set(db_names)]
        if not names:
            raise LocalizationError(f"no query images in {queries} (images already in the map are not queries)")
        query_list, query_configs = folder_queries(image_root, names, estimator)
    elif queries.is_file():
        image_root = images
        query_list = parse_query_list(queries)
        missing = [n for n, _ in query_list if not (image_root / n).is_file()]
        if missing:
            raise LocalizationError(f"{len(missing)} queries of {queries} are not in {image_root}: "
                                f"{', '.join(missing[:10])}")
    else:
        raise FileNotFoundError(f"queries not found: {queries} (a folder of photos or a query list)")
    query_names = [n for n, _ in query_list]
    logger.info("Localizing %d queries in %s (%d registered images, %d points).", len(query_names), model,
                len(db_names), rec.num_points3D())

    t = time.perf_counter()
    pairs_path = make_query_pairs(pairs, query_names, db_names, image_root, outputs, conf)
    stages["pairs"] = time.perf_counter() - t
    if not parse_pairs(pairs_path):
        raise LocalizationError(f"no query has a pair with a map image in {pairs_path}: nothing to match")
    t = time.perf_counter()
    features_q = outputs / "feats-localization.h5"
    matches = outputs / f"{conf['output']}_{pairs_path.stem}.h5"
    # matches index the map's keypoints: after a new map (or another conf) the finished pairs are stale
    settings = {"conf": conf, "image_root": str(image_root)}
    reason = stale_reason(outputs, QUERY_MATCHING, [], [map_features], settings)
    if not overwrite and reason is not None and read_stamp(outputs, QUERY_MATCHING) is not None:
        logger.warning("Matching every query again in %s: %s.", outputs, reason)
        overwrite = True
    match_dense(conf, pairs_path, image_root, matches=matches, features=features_q, features_ref=[map_features],
                max_kps=None, overwrite=overwrite)
    write_stamp(outputs, QUERY_MATCHING, [map_features], settings)
    stages["matching"] = time.perf_counter() - t

    t = time.perf_counter()
    results = outputs / "results.txt"
    loc = localize_sfm(rec, query_list, pairs_path, features_q, matches, results, ransac_thresh=ransac_thresh,
                       covisibility_clustering=covisibility_clustering, estimator=estimator, seed=seed,
                       query_configs=query_configs)
    stages["localization"] = time.perf_counter() - t

    pair_counts: dict[str, int] = {}
    for q, _ in parse_pairs(pairs_path):
        pair_counts[q] = pair_counts.get(q, 0) + 1
    total_pairs = max(sum(pair_counts.values()), 1)
    for name, entry in loc["queries"].items():
        entry["pnp_seconds"] = entry["seconds"]
        entry["num_pairs"] = pair_counts.get(name, 0)
        entry["seconds"] = round(entry["seconds"] + stages["matching"] * pair_counts.get(name, 0) / total_pairs, 3)
    summary = {**loc, "model": str(model), "images": str(images), "image_root": str(image_root),
               "queries_from": str(queries), "pairs": str(pairs_path), "features": str(features_q),
               "map_features": str(map_features), "matches": str(matches), "conf": conf,
               "stage_seconds": {k: round(v, 2) for k, v in stages.items()},
               "seconds": round(time.perf_counter() - t_start, 2)}
    (outputs / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


def format_summary(summary: Mapping[str, Any]) -> str:
    """A table for people: status, inliers and seconds per query, then the totals."""
    rows = [f"{'query':<32} {'status':<10} {'inliers':>7} {'matches':>7} {'seconds':>8}  focal"]
    for name, e in summary["queries"].items():
        focal = ""
        if e.get("camera"):
            params = e["camera"]["params"]
            focal = f"{params[0]:.1f}" if params else ""
        rows.append(f"{name[-32:]:<32} {e['status']:<10} {e['num_inliers']:>7} {e['num_matches']:>7} "
                    f"{e['seconds']:>8.1f}  {focal}")
    n = summary["num_queries"]
    secs = ", ".join(f"{k} {v:.1f} s" for k, v in summary["stage_seconds"].items())
    per_query = np.mean([e["seconds"] for e in summary["queries"].values()]) if n else float("nan")
    rows.append(f"localized {summary['localized']} / {n} queries ({summary['fallback']} fallback poses, "
                f"{summary['failed']} failed, {summary['skipped']} skipped); {per_query:.1f} s per query")
    rows.append(f"time: {secs}; results: {summary['results']}")
    return "\n".join(rows)


__all__ = ["localize_images", "format_summary", "read_map", "load_conf", "folder_queries", "make_query_pairs",
           "MapError", "DEFAULT_NUM_RETRIEVED"]

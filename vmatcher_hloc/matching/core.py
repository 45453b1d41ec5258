"""hloc ``match_dense.main`` / ``match_and_assign`` without hloc, crash-safe and vectorised.

Flow: parse and deduplicate pairs -> skip pairs complete in the matches file -> dense pass into the staging folder
(resumable) -> aggregation (hloc order, :mod:`.merge`) -> write complete pairs and keypoints to temporary copies
of the output files -> atomic two-file commit (:mod:`.h5io`).

Differences from hloc, all deliberate: pairs are matched and written in file order (hloc: ``set`` order); a pair
is done only when it has ``matches0`` (hloc's resume bug); images are checked before matching (all missing names
in one error); a pair key shared by two different pairs (``a/b-c.jpg`` vs ``a-b/c.jpg``) is an error; an image
with no keypoints gets ``keypoints`` (0, 2) float32 and ``score`` (0,) float32 (hloc: (0,) and float64).
"""

from __future__ import annotations

import hashlib
import json
import logging
import pprint
import time
from itertools import chain
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..errors import ImageError, VMatcherError
from ..pairs import parse_pairs, unique_pairs
from ..rotation import parse_rotations
from . import merge
from .dense import run_dense
from .executors import Executor, resolve_executor
from ..h5io import (Staging, check_name, check_room_for_copies, commit, is_complete_pair, is_pair_group,
                   list_feature_names, names_to_pair, open_h5, pair_keys, start_copy, write_features, write_pair)

logger = logging.getLogger("vmatcher_hloc.matching")

#: staging flush policy (pairs per chunk file, seconds between flushes); tests lower them
FLUSH_PAIRS = 64
FLUSH_SECONDS = 30.0
MAX_LISTED_MISSING = 200
#: root attribute of a matches file: the dense settings its pairs were matched with (JSON, see dense_settings)
SETTINGS_ATTR = "vmatcher_dense_settings"


class PairsError(VMatcherError):
    """Pairs that cannot be stored in hloc's layout (bad names, colliding pair keys)."""


class StaleMatchesError(VMatcherError):
    """A matches file holds pairs matched with other dense settings (weights, variant, resolution, ...)."""


def check_pairs(pairs: Sequence[tuple[str, str]]) -> None:
    """Reject names hloc's layout cannot hold and distinct pairs that share a pair key."""
    bad = sorted({f"{n!r} ({why})" for n in chain.from_iterable(pairs) if (why := check_name(n))})
    if bad:
        raise PairsError(f"image names not usable as HDF5 paths: {', '.join(bad[:20])}")
    owner: dict[str, tuple[str, str]] = {}
    for p in pairs:
        for key in (names_to_pair(*p), names_to_pair(p[1], p[0])):
            other = owner.setdefault(key, p)
            if other != p and other != p[::-1]:
                raise PairsError(f"pairs {other} and {p} map to the same HDF5 key {key!r} ('/' becomes '-' in pair "
                                 "keys); rename one of the images")


def check_images(image_dir: Path, names: Sequence[str], report: Path) -> None:
    """One error listing every missing image (written in full to ``report`` when long)."""
    missing = [n for n in sorted(set(names)) if not (image_dir / n).is_file()]
    if not missing:
        return
    shown = missing[:MAX_LISTED_MISSING]
    extra = ""
    if len(missing) > len(shown):
        report.write_text("\n".join(missing))
        extra = f" ... and {len(missing) - len(shown)} more (full list in {report})"
    raise ImageError(f"{len(missing)} images named in the pairs are missing from {image_dir}: "
                     f"{', '.join(shown)}{extra}")


def _settings(conf: dict) -> dict:
    """The conf keys the dense matches depend on: model and preprocessing.

    ``rotations`` enters in its normalised form and only when a search is on, so equivalent lists agree and
    files written before the key existed still resume; ``backbone_cache_mb`` changes speed, not matches.
    """
    model = {k: v for k, v in conf["model"].items() if k not in ("rotations", "backbone_cache_mb")}
    rotations = parse_rotations(conf["model"].get("rotations"))
    if rotations != (0,):
        model["rotations"] = list(rotations)
    return {"model": model, "preprocessing": conf.get("preprocessing", {})}


def dense_settings(conf: dict) -> str:
    """The settings a matches file records (``SETTINGS_ATTR``), as sorted JSON."""
    return json.dumps(_settings(conf), sort_keys=True, default=str)


def fingerprint(conf: dict, image_dir: Path) -> str:
    """What the raw staged matches depend on: the dense settings and the image folder."""
    blob = json.dumps({**_settings(conf), "image_dir": str(Path(image_dir).resolve())}, sort_keys=True,
                      default=str)
    return hashlib.sha1(blob.encode()).hexdigest()


def _stored_settings(match_path: Path) -> str | None:
    """The settings recorded in an existing matches file (None: no file, or one written by hloc / older code)."""
    if not match_path.exists():
        return None
    with open_h5(match_path) as fd:
        value = fd.attrs.get(SETTINGS_ATTR)
    return value.decode() if isinstance(value, bytes) else value


def _check_settings(match_path: Path, stored: str | None, current: str) -> None:
    """Refuse to add to (or reuse) a matches file made with other dense settings: its pairs would be stale."""
    if stored is None or stored == current:
        return
    old, new = json.loads(stored), json.loads(current)
    diff = [f"{section}.{k}: {old.get(section, {}).get(k)!r} -> {new[section].get(k)!r}"
            for section in new for k in sorted(set(old.get(section, {})) | set(new[section]))
            if old.get(section, {}).get(k) != new[section].get(k)]
    raise StaleMatchesError(f"{match_path} holds matches made with other settings ({'; '.join(diff)}); "
                            "delete it or choose another output folder to match again (match_dense: "
                            "overwrite=True; `vmatcher-hloc match`: --overwrite)")


def _done_pairs(match_path: Path, pairs: Sequence[tuple[str, str]]) -> set:
    """Pairs whose group (any of the four hloc keys) is complete in the matches file."""
    if not match_path.exists():
        return set()
    with open_h5(match_path) as fd:
        return {p for p in pairs if any(is_complete_pair(fd, k) for k, _ in pair_keys(*p))}


def _load_features(paths: Sequence[Path], names: set) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray | None]]:
    """Keypoints (and ``scores`` if stored) of ``names`` from reference files; a later file wins (hloc)."""
    name2ref = {}
    for i, p in enumerate(paths):
        for n in list_feature_names(p):
            name2ref[n] = i
    kps, scores = {}, {}
    handles = {}
    try:
        for name in sorted(names & set(name2ref)):
            i = name2ref[name]
            fd = handles.get(i) or handles.setdefault(i, open_h5(paths[i]))
            grp = fd[name]
            kps[name] = grp["keypoints"][()]
            scores[name] = grp["scores"][()] if "scores" in grp else None
    finally:
        for fd in handles.values():
            fd.close()
    return kps, scores


def _stats(values: Sequence[int]) -> str:
    if not len(values):
        return "none"
    v = np.asarray(values)
    return f"mean {v.mean():.1f}, median {np.median(v):.0f}, min {v.min()}, max {v.max()}"


@torch.no_grad()
def match_and_assign(conf: dict, pairs_path: Path, image_dir: Path, match_path: Path, feature_path_q: Path,
                     feature_paths_refs: list[Path] | None = None, max_kps: int | None = 8192,
                     overwrite: bool = False, progress: bool = True,
                     executor: Executor | str | None = None) -> None:
    """hloc ``match_and_assign``: dense matching, keypoint merging, (re)assignment, crash-safe writes.

    ``executor`` runs the dense pass (:func:`.executors.resolve_executor`: this process by default, or a
    :class:`.executors.RayExecutor`); everything else runs here.
    """
    t_start = time.perf_counter()
    executor = resolve_executor(executor)
    image_dir, match_path, feature_path_q = Path(image_dir), Path(match_path), Path(feature_path_q)
    refs = [Path(p) for p in (feature_paths_refs or [])]  # never mutate the caller's list (hloc does)
    for path in refs:
        if not path.exists():
            raise FileNotFoundError(f"Reference feature file {path}.")
    if not image_dir.is_dir():
        raise FileNotFoundError(f"image folder not found: {image_dir}")
    match_path.parent.mkdir(parents=True, exist_ok=True)
    feature_path_q.parent.mkdir(parents=True, exist_ok=True)

    settings, stored_settings = dense_settings(conf), _stored_settings(match_path)
    if not overwrite:
        _check_settings(match_path, stored_settings, settings)
    staging = Staging(match_path, fingerprint(conf, image_dir), FLUSH_PAIRS, FLUSH_SECONDS).open()
    try:
        all_pairs = unique_pairs(parse_pairs(pairs_path))
        check_pairs(all_pairs)
        done = set() if overwrite else _done_pairs(match_path, all_pairs)
        pairs = [p for p in all_pairs if p not in done]
        required = set(chain.from_iterable(pairs))
        ref_names = set(chain.from_iterable(list_feature_names(p) for p in refs))
        existing_refs = required & ref_names
        required -= existing_refs
        if feature_path_q.exists():
            existing_queries = set(list_feature_names(feature_path_q))
            refs.append(feature_path_q)
            existing_refs |= existing_queries
            if not overwrite:
                required -= existing_queries
        if not pairs and not required:
            logger.info("All pairs exist. Skipping dense matching.")
            staging.remove()
            return

        keys = {p: names_to_pair(*p) for p in pairs}
        staged = {p for p in pairs if keys[p] in staging and staging.flipped[keys[p]] == (p[0] in existing_refs)}
        to_match = [p for p in pairs if p not in staged]
        check_images(image_dir, list(chain.from_iterable(to_match)), Path(str(match_path) + ".missing.txt"))
        check_room_for_copies([match_path, feature_path_q])
        logger.info("%d pairs: %d already in %s, %d staged from an interrupted run, %d to match.",
                    len(all_pairs), len(done), match_path.name, len(pairs) - len(to_match), len(to_match))
        t_dense = time.perf_counter()
        executor.run(conf, to_match, image_dir, staging, existing_refs, progress)
        t_dense = time.perf_counter() - t_dense

        logger.info("Assigning matches...")
        t_agg = time.perf_counter()
        involved = set(chain.from_iterable(pairs))
        ref_kps, ref_scores = _load_features(refs, involved)
        if ref_kps:
            logger.info("Loading keypoints from %d images.", len(ref_kps))
        fixed = {n: k for n, k in ref_kps.items() if n not in required}
        seeds = {n: (k, ref_scores[n]) for n, k in ref_kps.items() if n in required}
        if required:
            logger.info("Aggregating keypoints for %d images.", len(required))
        order = merge.sort_pairs(pairs)
        n_matches = []

        def read_raw(a, b):
            raw = staging.read(keys[(a, b)])
            n_matches.append(len(raw[2]))
            return raw

        with tqdm(total=len(order), smoothing=0.1, disable=not progress, desc="keypoint aggregation") as bar:
            features, matches0 = merge.aggregate(order, read_raw, required, fixed, conf["max_error"],
                                                 conf["cell_size"], max_kps, seeds, progress=bar)
        n_kps = sum(len(k) for k, _ in features.values())
        if required:
            logger.info("Finished assignment, found %s keypoints/image (avg.), total %d.",
                        round(n_kps / len(required), 1), n_kps)
        t_agg = time.perf_counter() - t_agg

        t_write = time.perf_counter()
        renames = []
        if features:
            tmp = start_copy(feature_path_q)
            with h5py.File(str(tmp), "a") as fd:
                for name, (kps, score) in features.items():
                    write_features(fd, name, kps, score)
            renames.append((tmp, feature_path_q))
        if max_kps is not None:
            logger.info("Reassign matches with max_error=%s.", conf["max_error"])
            final = {**fixed, **{n: k for n, (k, _) in features.items()}}
            empty = np.zeros((0, 2), np.float32)
            trees = merge.LRU(lambda n: merge.FixedKeypoints(final.get(n, empty)))
        new_file = not match_path.exists()
        tmp = start_copy(match_path)
        with h5py.File(str(tmp), "a") as fd:
            if new_file or overwrite or stored_settings == settings:  # never vouch for pairs of unknown origin
                fd.attrs[SETTINGS_ATTR] = settings
            for name0, name1 in tqdm(pairs, disable=not progress, desc="writing matches"):
                key = keys[(name0, name1)]
                kpts0, kpts1, scores = staging.read(key)
                if max_kps is not None:
                    m0, s0 = merge.assign_matches(kpts0, kpts1, scores, trees.get_item(name0),
                                                  trees.get_item(name1), conf["max_error"])
                else:
                    m0, s0 = matches0[(name0, name1)]
                for stale, _ in pair_keys(name0, name1):  # incomplete or overwritten groups in any form
                    if stale != key and is_pair_group(fd, stale):
                        del fd[stale]
                write_pair(fd, key, dict(keypoints0=kpts0, keypoints1=kpts1, scores=scores, matches0=m0,
                                         matching_scores0=s0))
        renames.append((tmp, match_path))
        staging.close()
        commit(staging.dir, renames)
        staging.remove()
        t_write = time.perf_counter() - t_write

        per_image = [len(k) for k, _ in features.values()]
        logger.info("Summary: %d pairs written (%d matched now), matches/pair: %s; %d images quantized, "
                    "keypoints/image: %s; time: dense %.1f s, aggregation %.1f s, writing %.1f s, total %.1f s.",
                    len(pairs), len(to_match), _stats(n_matches), len(features), _stats(per_image),
                    t_dense, t_agg, t_write, time.perf_counter() - t_start)
    finally:
        staging.close()


@torch.no_grad()
def main(conf: dict, pairs: Path, image_dir: Path, export_dir: Path | None = None,
         matches: Path | None = None, features: Path | str | None = None,
         features_ref: Path | list[Path] | None = None, max_kps: int | None = 8192,
         overwrite: bool = False, executor: Executor | str | None = None) -> tuple[Path, Path]:
    """hloc ``match_dense.main``: same arguments, output names and return value ``(features, matches)``.

    ``executor``: where the dense pass runs (default this process; ``RayExecutor(...)`` for a Ray cluster).
    """
    logger.info("Extracting semi-dense features with configuration:\n%s", pprint.pformat(conf))
    pairs = Path(pairs)
    if features is None:
        features = "feats_"
    if isinstance(features, Path):
        features_q = features
        if matches is None:
            raise ValueError("Either provide both features and matches as Path or both as names.")
    else:
        if export_dir is None:
            raise ValueError("Provide an export_dir if features and matches are not file paths: "
                             f"{features}, {matches}.")
        features_q = Path(export_dir, f'{features}{conf["output"]}.h5')
        if matches is None:
            matches = Path(export_dir, f'{conf["output"]}_{pairs.stem}.h5')
    if features_ref is None:
        features_ref = []
    elif isinstance(features_ref, list):
        features_ref = list(features_ref)
    elif isinstance(features_ref, Path):
        features_ref = [features_ref]
    else:
        raise TypeError(str(features_ref))
    match_and_assign(conf, pairs, image_dir, Path(matches), features_q, features_ref, max_kps, overwrite,
                     executor=executor)
    return features_q, Path(matches)


def match_dense(conf: dict, pairs: list[tuple[str, str]], image_dir: Path, match_path: Path,
                existing_refs: Sequence[str] | None = ()) -> None:
    """hloc ``match_dense`` signature: raw dense matches of ``pairs`` into the staging folder of ``match_path``.

    (The final matches file receives a pair only together with its ``matches0``, see :func:`match_and_assign`.)
    """
    staging = Staging(Path(match_path), fingerprint(conf, Path(image_dir)), FLUSH_PAIRS, FLUSH_SECONDS).open()
    try:
        run_dense(conf, list(pairs), Path(image_dir), staging, existing_refs or ())
    finally:
        staging.close()

"""A plain, obviously-correct transcription of hloc's keypoint merging, the reference for the vectorised code.

A line-by-line transcription of hloc 1.5 ``match_dense.py`` (``to_cpts``, ``assign_keypoints``,
``get_unique_matches``, ``kpids_to_matches0``, ``load_keypoints`` seeding, ``aggregate_matches``,
``assign_matches``) with the HDF5 reads replaced by a dict of raw matches: Python loops, tuples and
``Counter``s. ``bench_merge.py`` times the package against it and ``tests/test_matching_reference.py`` checks it.
"""

from collections import Counter, defaultdict
from itertools import chain

import numpy as np
from scipy.spatial import KDTree


def ref_to_cpts(kpts, ps):
    if ps > 0.0:
        kpts = np.round(np.round((kpts + 0.5) / ps) * ps - 0.5, 2)
    return [tuple(cpt) for cpt in kpts]


def ref_assign_keypoints(kpts, other_cpts, max_error, update=False, ref_bins=None, scores=None, cell_size=None):
    if not update:
        if len(other_cpts) == 0 or len(kpts) == 0:
            return np.full(len(kpts), -1)
        dist, kpt_ids = KDTree(np.array(other_cpts)).query(kpts)
        valid = dist <= max_error
        kpt_ids[~valid] = -1
        return kpt_ids
    ps = cell_size if cell_size is not None else max_error
    ps = max(ps, max_error)
    assert isinstance(other_cpts, list)
    kpt_ids = []
    cpts = ref_to_cpts(kpts, ps)
    bpts = ref_to_cpts(kpts, int(max_error))
    cp_to_id = {val: i for i, val in enumerate(other_cpts)}
    for i, (cpt, bpt) in enumerate(zip(cpts, bpts)):
        try:
            kid = cp_to_id[cpt]
        except KeyError:
            kid = len(cp_to_id)
            cp_to_id[cpt] = kid
            other_cpts.append(cpt)
            if ref_bins is not None:
                ref_bins.append(Counter())
        if ref_bins is not None:
            score = scores[i] if scores is not None else 1
            ref_bins[cp_to_id[cpt]][bpt] += score
        kpt_ids.append(kid)
    return np.array(kpt_ids)


def ref_get_grouped_ids(array):
    idx_sort = np.argsort(array)
    sorted_array = array[idx_sort]
    _, ids, _ = np.unique(sorted_array, return_counts=True, return_index=True)
    return np.split(idx_sort, ids[1:])


def ref_get_unique_matches(match_ids, scores):
    isets1 = ref_get_grouped_ids(match_ids[:, 0])
    isets2 = ref_get_grouped_ids(match_ids[:, 1])
    uid1s = [ids[scores[ids].argmax()] for ids in isets1 if len(ids) > 0]
    uid2s = [ids[scores[ids].argmax()] for ids in isets2 if len(ids) > 0]
    uids = list(set(uid1s).intersection(uid2s))
    return match_ids[uids], scores[uids]


def ref_matches_to_matches0(matches, scores):
    if len(matches) == 0:
        return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.float16)
    n_kps0 = np.max(matches[:, 0]) + 1
    matches0 = -np.ones((n_kps0,))
    scores0 = np.zeros((n_kps0,))
    matches0[matches[:, 0]] = matches[:, 1]
    scores0[matches[:, 0]] = scores
    return matches0.astype(np.int32), scores0.astype(np.float16)


def ref_kpids_to_matches0(kpt_ids0, kpt_ids1, scores):
    valid = (kpt_ids0 != -1) & (kpt_ids1 != -1)
    matches = np.dstack([kpt_ids0[valid], kpt_ids1[valid]]).reshape(-1, 2)
    matches, scores = ref_get_unique_matches(matches, scores[valid])
    return ref_matches_to_matches0(matches, scores)


def ref_merge(conf, pairs, raw, required, fixed=None, seeds=None, max_kps=None):
    """hloc's load_keypoints + aggregate_matches + assign_matches on in-memory raw matches.

    ``raw[(n0, n1)] = (kpts0, kpts1, scores)``; ``fixed[name]`` = reference keypoints; ``seeds[name]`` = keypoints
    of a re-quantized image (weight 1.0, as hloc's match_dense features store no ``scores``).
    Returns ``(features {name: (keypoints, score)}, matches {pair: (matches0, matching_scores0)})``.
    """
    cpdict, bindict = defaultdict(list), defaultdict(list)
    for name, kps in (fixed or {}).items():
        cpdict[name] = kps
    for name, kps in (seeds or {}).items():
        ref_assign_keypoints(kps, cpdict[name], conf["max_error"], True, bindict[name],
                             [1.0 for _ in range(kps.shape[0])], conf["cell_size"])
    required = set(required) - {k for k, v in cpdict.items() if isinstance(v, np.ndarray)}
    pairs_per_q = Counter(list(chain(*pairs)))
    pairs_score = [min(pairs_per_q[i], pairs_per_q[j]) for i, j in pairs]
    pairs = [p for _, p in sorted(zip(pairs_score, pairs))]
    features, matches = {}, {}
    for name0, name1 in pairs:
        kpts0, kpts1, scores = raw[(name0, name1)]
        update0, update1 = name0 in required, name1 in required
        if update0 and not update1 and max_kps is None:
            max_error0 = cell_size0 = 0.0
        else:
            max_error0, cell_size0 = conf["max_error"], conf["cell_size"]
        ids0 = ref_assign_keypoints(kpts0, cpdict[name0], max_error0, update0, bindict[name0], scores, cell_size0)
        ids1 = ref_assign_keypoints(kpts1, cpdict[name1], conf["max_error"], update1, bindict[name1], scores,
                                    conf["cell_size"])
        matches[(name0, name1)] = ref_kpids_to_matches0(ids0, ids1, scores)
        for name in (name0, name1):
            pairs_per_q[name] -= 1
            if pairs_per_q[name] > 0 or name not in required:
                continue
            kp_score = [c.most_common(1)[0][1] for c in bindict[name]]
            cpdict[name] = np.array([c.most_common(1)[0][0] for c in bindict[name]], dtype=np.float32)
            if max_kps:
                top_k = min(max_kps, cpdict[name].shape[0])
                top_k = np.argsort(kp_score)[::-1][:top_k]
                cpdict[name] = cpdict[name][top_k]
                kp_score = np.array(kp_score)[top_k]
            features[name] = (cpdict[name], np.asarray(kp_score))
            del bindict[name]
    if max_kps is not None:
        for name0, name1 in pairs:
            kpts0, kpts1, scores = raw[(name0, name1)]
            ids0 = ref_assign_keypoints(kpts0, cpdict[name0], conf["max_error"])
            ids1 = ref_assign_keypoints(kpts1, cpdict[name1], conf["max_error"])
            matches[(name0, name1)] = ref_kpids_to_matches0(ids0, ids1, scores)
    return features, matches

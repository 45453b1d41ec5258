"""A plain, obviously-correct reference of hloc's keypoint merging, used to check the vectorised code.

This is a line-by-line transcription of hloc 1.5 ``match_dense.py`` (``to_cpts``, ``assign_keypoints``,
``get_unique_matches``, ``kpids_to_matches0``, ``load_keypoints`` seeding, ``aggregate_matches``,
``assign_matches``) with the HDF5 reads replaced by a dict of raw matches. Python loops, tuples and ``Counter``s.
The transcription lives in ``benchmarks/hloc_merge_reference.py`` (``bench_merge.py`` times against it).
"""

import numpy as np

from benchmarks.hloc_merge_reference import ref_to_cpts, ref_assign_keypoints, ref_get_grouped_ids, ref_get_unique_matches, ref_matches_to_matches0, ref_kpids_to_matches0, ref_merge


# -- the reference reproduces hand-worked examples ------------------------------------------------------------------

def test_reference_to_cpts_examples():  # cell centres of a ps-pixel grid, ps 0: unchanged
    assert ref_to_cpts(np.array([[0.2, 10.3]], np.float32), 1) == [(0.5, 10.5)]
    assert ref_to_cpts(np.array([[10.7, 3.49]], np.float32), 2) == [(11.5, 3.5)]
    assert ref_to_cpts(np.array([[10.7, 3.49]], np.float32), 8) == [(7.5, -0.5)]
    assert ref_to_cpts(np.array([[10.7, 3.49]], np.float32), 0) == [(np.float32(10.7), np.float32(3.49))]


def test_reference_unique_matches_keeps_mutual_best():
    ids0, ids1 = np.array([0, 0, 1, 2]), np.array([5, 6, 6, -1])
    scores = np.array([0.9, 0.8, 0.95, 0.99], np.float32)
    m0, s0 = ref_kpids_to_matches0(ids0, ids1, scores)
    # id0 0 keeps index 0 (0.9); id1 6 keeps index 2 (0.95) -> index 1 is dropped; index 3 invalid
    assert m0.tolist() == [5, 6] and m0.dtype == np.int32 and s0.dtype == np.float16
    assert np.allclose(s0, [0.9, 0.95], atol=1e-3)

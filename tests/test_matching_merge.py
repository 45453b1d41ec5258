"""The vectorised merging equals the plain hloc reference (tests/test_matching_reference.py) on random inputs."""

import numpy as np
import pytest

from tests.helpers import merge_in_memory
from tests.test_matching_reference import ref_kpids_to_matches0, ref_merge, ref_to_cpts
from vmatcher_hloc.matching import merge


def random_scene(rng, n_images=6, n_pairs=9, n_matches=(0, 400), size=(96, 80), discrete=False, names=None):
    names = names or [f"im{i}.jpg" for i in range(n_images)]
    all_pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    pick = rng.choice(len(all_pairs), size=min(n_pairs, len(all_pairs)), replace=False)
    pairs = [all_pairs[i] if rng.random() < 0.7 else all_pairs[i][::-1] for i in pick]
    raw = {}
    for p in pairs:
        m = int(rng.integers(*n_matches)) if rng.random() > 0.1 else 0
        # clustered keypoints so cells and sub-bins collect several matches, a few near the border
        centres = rng.uniform(-0.5, np.array(size) - 0.5, size=(max(m // 6, 1), 2))
        k0 = centres[rng.integers(0, len(centres), m)] + rng.normal(0, 1.5, (m, 2))
        k1 = rng.uniform(-0.5, np.array(size) - 0.5, size=(m, 2))
        if discrete:  # ties in scores and in sub-bin sums
            s = rng.choice([0.25, 0.5, 0.75, 1.0], size=m)
        else:
            s = rng.uniform(0.05, 1.0, size=m)
        raw[p] = (k0.astype(np.float32), k1.astype(np.float32), s.astype(np.float32))
    return names, pairs, raw


def assert_same(ours, ref, empty_as_hloc=False):
    f_ours, m_ours = ours
    f_ref, m_ref = ref
    assert list(f_ours) == list(f_ref)  # same images, same finishing order
    for name, (kps, score) in f_ref.items():
        k, s = f_ours[name]
        if len(kps) == 0:  # documented deviation: (0, 2) float32 instead of hloc's (0,) + float64 (0,)
            assert k.shape == (0, 2) and k.dtype == np.float32 and s.shape == (0,) and s.dtype == np.float32
            continue
        assert k.dtype == kps.dtype == np.float32 and np.array_equal(k, kps), name
        assert s.dtype == score.dtype and np.array_equal(s, score), name
    assert set(m_ours) == set(m_ref)
    for p, (m0, s0) in m_ref.items():
        assert m_ours[p][0].dtype == np.int32 and m_ours[p][1].dtype == np.float16
        assert np.array_equal(m_ours[p][0], m0), p
        assert np.array_equal(m_ours[p][1], s0), p


CONFS = [dict(max_error=1, cell_size=1), dict(max_error=2, cell_size=8), dict(max_error=4, cell_size=4),
         dict(max_error=2, cell_size=None), dict(max_error=1.5, cell_size=3), dict(max_error=0.5, cell_size=2)]


@pytest.mark.parametrize("conf", CONFS, ids=lambda c: f"e{c['max_error']}c{c['cell_size']}")
@pytest.mark.parametrize("max_kps", [None, 0, 40, 8192])
@pytest.mark.parametrize("discrete", [False, True])
def test_merge_equals_reference(conf, max_kps, discrete):
    rng = np.random.default_rng(hash((conf["max_error"], conf["cell_size"], max_kps, discrete)) % 2**32)
    for _ in range(3):
        names, pairs, raw = random_scene(rng, discrete=discrete)
        required = set(n for p in pairs for n in p)
        ours = merge_in_memory(conf, pairs, raw, required, max_kps=max_kps)
        assert_same(ours, ref_merge(conf, pairs, raw, required, max_kps=max_kps))


@pytest.mark.parametrize("max_kps", [None, 30])
def test_merge_with_fixed_references_and_localization_mode(max_kps):
    """Database images fixed (anchoring / localization stage); queries are name0 -> raw keypoints if max_kps None."""
    rng = np.random.default_rng(7)
    conf = dict(max_error=2, cell_size=8)
    for _ in range(4):
        names, pairs, raw = random_scene(rng, n_images=7, n_pairs=14, discrete=True)
        fixed = {n: rng.uniform(-0.5, 90, size=(int(rng.integers(0, 300)), 2)).astype(np.float32)
                 for n in names[:3]}
        required = set(n for p in pairs for n in p) - set(fixed)
        ours = merge_in_memory(conf, pairs, raw, required, fixed=fixed, max_kps=max_kps)
        assert_same(ours, ref_merge(conf, pairs, raw, required, fixed=fixed, max_kps=max_kps))


def test_merge_localization_mode_keeps_raw_query_keypoints():
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.arange(20), np.arange(10)), -1).reshape(-1, 2) * 10.0
    k0 = (grid + rng.uniform(-0.3, 0.3, grid.shape)).astype(np.float32)  # 200 points 10 px apart
    raw = {("q.jpg", "db.jpg"): (k0, k0 + 1, rng.uniform(0.1, 1, 200).astype(np.float32))}
    fixed = {"db.jpg": (k0 + 1)[:150]}
    feats, matches = merge_in_memory(dict(max_error=2, cell_size=8), list(raw), raw, {"q.jpg"}, fixed=fixed)
    assert np.array_equal(feats["q.jpg"][0], k0)  # each distinct raw coordinate is its own keypoint
    # the first 150 snap to their database keypoint (1.4 px away); the rest find none within 2 px
    assert np.array_equal(matches[("q.jpg", "db.jpg")][0], np.arange(150))


@pytest.mark.parametrize("max_kps", [None, 25, 8192])
def test_merge_with_seeds_overwrite_mode(max_kps):
    """overwrite=True re-quantizes images of the features file seeded with their old keypoints at weight 1.0."""
    rng = np.random.default_rng(11)
    conf = dict(max_error=2, cell_size=8)
    for _ in range(4):
        names, pairs, raw = random_scene(rng, discrete=bool(rng.integers(2)))
        required = set(n for p in pairs for n in p)
        seeds = {n: np.round(rng.uniform(-0.5, 90, size=(int(rng.integers(0, 60)), 2))).astype(np.float32) - 0.5
                 for n in sorted(required)[:3]}
        ours = merge_in_memory(conf, pairs, raw, required, seeds={n: (k, None) for n, k in seeds.items()},
                               max_kps=max_kps)
        ref = ref_merge(conf, pairs, raw, required, seeds=seeds, max_kps=max_kps)
        assert_same(ours, ref)
    # a seed-only winning bin is a Python float in hloc -> float64 scores, reproduced
    assert any(s.dtype == np.float64 for s in (v[1] for v in ours[0].values()))


def test_kpids_to_matches0_ties_and_empty():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(0, 60))
        ids0 = rng.integers(-1, 8, n)
        ids1 = rng.integers(-1, 8, n)
        scores = rng.choice([0.5, 1.0], n).astype(np.float32)
        ours = merge.kpids_to_matches0(ids0, ids1, scores)
        ref = ref_kpids_to_matches0(ids0, ids1, scores)
        assert np.array_equal(ours[0], ref[0]) and np.array_equal(ours[1], ref[1])
        assert ours[0].dtype == np.int32 and ours[1].dtype == np.float16


def test_to_cpts_matches_reference():
    rng = np.random.default_rng(1)
    k = rng.uniform(-1, 300, (1000, 2)).astype(np.float32)
    for ps in (0, 1, 2, 3, 4, 8, 1.5):
        assert [tuple(c) for c in merge.to_cpts(k, ps)] == ref_to_cpts(k, ps)
    assert merge.to_cpts(np.array([[10.7, 3.49]], np.float32), 8).tolist() == [[7.5, -0.5]]


def test_sort_pairs_is_hlocs_order():
    pairs = [("b", "c"), ("a", "b"), ("a", "c"), ("c", "d")]
    # counts a2 b2 c3 d1 -> scores 2, 2, 2, 1
    assert merge.sort_pairs(pairs) == [("c", "d"), ("a", "b"), ("a", "c"), ("b", "c")]


def test_quantizer_consolidates_in_chunks_identically():
    rng = np.random.default_rng(5)
    batches = [(rng.uniform(0, 40, (300, 2)).astype(np.float32), rng.uniform(0, 1, 300).astype(np.float32))
               for _ in range(6)]
    out = []
    for limit in (10**9, 250):
        q = merge.Quantizer(buffer_limit=limit)
        ids = [q.assign(k, 2, 8, s) for k, s in batches]
        out.append((ids, q.finalize(None)))
    for a, b in zip(out[0][0], out[1][0]):
        assert np.array_equal(a, b)
    assert np.array_equal(out[0][1][0], out[1][1][0]) and np.array_equal(out[0][1][1], out[1][1][1])


@pytest.mark.parametrize("use_numba", [True, False])
def test_fixed_keypoints_snap_equals_kdtree_including_ties(monkeypatch, use_numba):
    """Grid/bounded fast paths answer only certain queries; equidistant ones go to hloc's exact KD-tree query."""
    from scipy.spatial import KDTree
    if not use_numba:
        monkeypatch.setattr(merge, "_nn_numba", None)
    elif merge._nn_numba is None:
        pytest.skip("numba unavailable")
    rng = np.random.default_rng(4)
    n_ties = 0
    for trial in range(24):
        me = [1, 2, 4, 1.5, 0.7, 2.0][trial % 6]
        n = int(rng.integers(1, 3000))
        ref = np.unique((np.round((rng.uniform(-1, 300, (n, 2)) + 0.5) / 2) * 2 - 0.5).astype(np.float32), axis=0)
        if trial % 3 == 0:
            ref = rng.uniform(-1, 300, (n, 2)).astype(np.float32)
        if trial % 5 == 0:
            ref = np.concatenate([ref, ref[:20]])  # duplicated keypoints: always a tie
        q = np.concatenate([np.floor(rng.uniform(-2, 302, (800, 2))) + 0.5, rng.uniform(-2, 302, (400, 2)),
                            ref[:100] + rng.choice([0, 1, -1, 0.5, me, -me], (min(100, len(ref)), 2))])
        q = q.astype(np.float32)
        d, i = KDTree(np.array(ref)).query(q)
        i[~(d <= me)] = -1
        assert np.array_equal(merge.FixedKeypoints(ref).assign(q, me), i)
        d2, _ = KDTree(np.array(ref)).query(q, k=2)
        n_ties += int(((d2[:, 0] == d2[:, 1]) & (d2[:, 0] <= me)).sum())
    assert n_ties > 100  # the inputs do exercise equidistant nearest keypoints
    assert (merge._nn_numba is not None) == use_numba  # the fast path really ran (no silent fallback)

"""match_dense.main end to end with a fake matcher: hloc's HDF5 layout, naming, bad input, stages."""

from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.test_matching_fakes import FakeDense, fake_conf, make_scene, write_pairs_file
from tests.test_matching_reference import ref_merge
from vmatcher_hloc import cli
from vmatcher_hloc.errors import HDF5FileError, ImageError
from vmatcher_hloc.matching import core, main
from vmatcher_hloc.h5io import find_pair, get_keypoints, get_matches, names_to_pair, names_to_pair_old

from tests.helpers import walk_h5

DB = ["db/a.png", "db/b.png", "db/sub dir/c d.png", "db/e.png"]
QUERIES = ["query/day/q 1.png", "query/night/q2.png"]
BLACK = "db/black.png"


@pytest.fixture(autouse=True)
def quiet(monkeypatch):
    monkeypatch.setattr(core, "FLUSH_PAIRS", 4)


def scene(tmp_path):
    images = make_scene(tmp_path / "images", DB + QUERIES + [BLACK], black=(BLACK,))
    sfm = [(a, b) for i, a in enumerate(DB) for b in DB[i + 1:]] + [(BLACK, DB[0]), (DB[1], DB[0])]  # + a duplicate
    return images, write_pairs_file(tmp_path / "pairs-db.txt", sfm)


def read_raw(path):
    raw = {}
    with h5py.File(path, "r") as fd:
        for top in fd.values():
            for grp in top.values():
                raw[grp.name.strip("/")] = tuple(grp[k][()] for k in ("keypoints0", "keypoints1", "scores"))
    return raw


def check_layout(features_path, matches_path, pairs, quantized):
    """Every group/dataset/dtype/shape of hloc's features and matches files, and nothing else."""
    feats = walk_h5(features_path)
    assert set(feats) == {f"{n}/{d}" for n in quantized for d in ("keypoints", "score")}
    with h5py.File(features_path, "r") as fd:
        n_kps = {}
        for n in quantized:
            k, s = fd[n]["keypoints"], fd[n]["score"]
            assert k.dtype == np.float32 and k.ndim == 2 and k.shape[1] == 2, n
            assert s.dtype == np.float32 and s.shape == (k.shape[0],), n
            assert not dict(fd[n].attrs) and not dict(k.attrs) and k.compression is None and k.chunks is None
            n_kps[n] = k.shape[0]
        for n in quantized:  # '/' in a name -> nested groups
            parts = n.split("/")
            for i in range(1, len(parts)):
                assert isinstance(fd["/".join(parts[:i])], h5py.Group)
    matches = walk_h5(matches_path)
    expected = {f"{names_to_pair(a, b)}/{d}" for a, b in pairs
                for d in ("keypoints0", "keypoints1", "scores", "matches0", "matching_scores0")}
    assert set(matches) == expected
    with h5py.File(matches_path, "r") as fd:
        for a, b in pairs:
            grp = fd[names_to_pair(a, b)]
            assert grp.name.count("/") == 2  # two levels: n0-with-dashes / n1-with-dashes
            assert list(grp.keys()) == sorted(["keypoints0", "keypoints1", "scores", "matches0", "matching_scores0"])
            k0, k1, sc, m0, s0 = (grp[d] for d in ("keypoints0", "keypoints1", "scores", "matches0",
                                                   "matching_scores0"))
            m = k0.shape[0]
            assert (k0.dtype, k0.shape) == (np.float32, (m, 2)) and (k1.dtype, k1.shape) == (np.float32, (m, 2))
            assert (sc.dtype, sc.shape) == (np.float32, (m,))
            assert m0.dtype == np.int32 and s0.dtype == np.float16 and m0.shape == s0.shape and m0.ndim == 1
            m0 = m0[()]
            if len(m0):
                assert m0[-1] != -1  # K = last matched id0 + 1
                assert m0.max() < n_kps.get(b, 10**9) and len(m0) <= n_kps.get(a, 10**9)
                assert (s0[()][m0 == -1] == 0).all()
    return n_kps


def compare_with_reference(features_path, matches_path, conf, pairs, required, fixed=None, seeds=None,
                           max_kps=8192):
    raw = read_raw(matches_path)
    raw = {(a, b): raw[names_to_pair(a, b)] for a, b in pairs}
    feats, m = ref_merge(conf, pairs, raw, required, fixed=fixed, seeds=seeds, max_kps=max_kps)
    with h5py.File(features_path, "r") as fd:
        for name, (k, s) in feats.items():
            if len(k) == 0:
                assert fd[name]["keypoints"].shape == (0, 2)
                continue
            assert np.array_equal(fd[name]["keypoints"][()], k), name
            assert np.array_equal(fd[name]["score"][()], s) and fd[name]["score"].dtype == s.dtype, name
    with h5py.File(matches_path, "r") as fd:
        for (a, b), (m0, s0) in m.items():
            assert np.array_equal(fd[names_to_pair(a, b)]["matches0"][()], m0), (a, b)
            assert np.array_equal(fd[names_to_pair(a, b)]["matching_scores0"][()], s0), (a, b)
    return feats


def test_layout_naming_values_and_empty_pair(tmp_path):
    images, pairs_path = scene(tmp_path)
    conf = fake_conf()
    feats_path, matches_path = main(conf, pairs_path, images, tmp_path / "out")
    assert feats_path == tmp_path / "out" / "feats_matches-vmatcher_aachen.h5"
    assert matches_path == tmp_path / "out" / "matches-vmatcher_aachen_pairs-db.h5"
    assert not Path(str(matches_path) + ".partial").exists()  # staging removed after the commit
    pairs = core.unique_pairs(core.parse_pairs(pairs_path))
    assert len(pairs) == 7  # reversed duplicate dropped
    n_kps = check_layout(feats_path, matches_path, pairs, DB + [BLACK])
    assert n_kps[BLACK] == 0 and all(n_kps[n] > 50 for n in DB)
    with h5py.File(matches_path, "r") as fd:  # zero-match pair: valid empty datasets
        grp = fd[names_to_pair(BLACK, DB[0])]
        assert grp["keypoints0"].shape == (0, 2) and grp["matches0"].shape == (0,)
        assert grp["matching_scores0"].dtype == np.float16
    compare_with_reference(feats_path, matches_path, conf, pairs, set(DB + [BLACK]))
    # readers: hloc's get_matches on a pair with spaces and sub-folders, both orders
    m, s = get_matches(matches_path, DB[0], DB[2])
    mr, _ = get_matches(matches_path, DB[2], DB[0])
    assert len(m) > 0 and np.array_equal(m, mr[:, ::-1])


def test_rerun_skips_and_legacy_keys(tmp_path, caplog):
    images, pairs_path = scene(tmp_path)
    conf = fake_conf()
    feats_path, matches_path = main(conf, pairs_path, images, tmp_path / "out")
    calls = FakeDense.calls
    with caplog.at_level("INFO"):
        main(conf, pairs_path, images, tmp_path / "out")
    assert FakeDense.calls == calls and "All pairs exist. Skipping dense matching." in caplog.text
    # a file written with legacy keys (names_to_pair_old, pre hloc PR #159) is read and counted as done
    legacy = tmp_path / "legacy.h5"
    with h5py.File(matches_path, "r") as src, h5py.File(legacy, "w") as dst:
        src.copy(src[names_to_pair(DB[0], DB[1])], dst, name=names_to_pair_old(DB[0], DB[1]))
    with h5py.File(legacy, "r") as fd:
        assert find_pair(fd, DB[0], DB[1]) == (names_to_pair_old(DB[0], DB[1]), False)
        assert find_pair(fd, DB[1], DB[0]) == (names_to_pair_old(DB[0], DB[1]), True)
    m_new, _ = get_matches(matches_path, DB[0], DB[1])
    assert np.array_equal(get_matches(legacy, DB[0], DB[1])[0], m_new)
    assert np.array_equal(get_matches(legacy, DB[1], DB[0])[0], m_new[:, ::-1])
    assert core._done_pairs(legacy, [(DB[0], DB[1]), (DB[0], DB[2])]) == {(DB[0], DB[1])}


def test_a_legacy_key_that_is_another_images_group_is_kept(tmp_path):
    """The legacy key of (a.png, b.png) is 'a.png_b.png', also the group of the pairs of image 'a.png_b.png'."""
    images = make_scene(tmp_path / "images", ["a.png", "b.png", "a.png_b.png", "c.png"])
    pairs_path = write_pairs_file(tmp_path / "p.txt", [("a.png_b.png", "c.png"), ("a.png", "b.png")])
    _, matches_path = main(fake_conf(), pairs_path, images, tmp_path / "out")
    with h5py.File(matches_path, "r") as fd:
        assert find_pair(fd, "a.png_b.png", "c.png") == (names_to_pair("a.png_b.png", "c.png"), False)
        assert find_pair(fd, "a.png", "b.png") == (names_to_pair("a.png", "b.png"), False)
    (tmp_path / "p.txt").write_text("a.png b.png\n")  # rewriting (a, b) alone keeps the other image's pairs
    main(fake_conf(), tmp_path / "p.txt", images, tmp_path / "out", overwrite=True)
    with h5py.File(matches_path, "r") as fd:
        assert "matches0" in fd[names_to_pair("a.png_b.png", "c.png")]


def test_missing_images_all_listed_before_matching(tmp_path):
    images, _ = scene(tmp_path)
    pairs_path = write_pairs_file(tmp_path / "p.txt", [(DB[0], "db/nope1.png"), ("x/nope 2.png", DB[1]),
                                                       (DB[0], DB[1]), ("db/nope1.png", "nope3.png")])
    calls = FakeDense.calls
    with pytest.raises(ImageError) as err:
        main(fake_conf(), pairs_path, images, tmp_path / "out")
    msg = str(err.value)
    assert "3 images" in msg and all(n in msg for n in ("db/nope1.png", "x/nope 2.png", "nope3.png"))
    assert FakeDense.calls == calls  # nothing matched
    assert not (tmp_path / "out" / "matches-vmatcher_aachen_p.h5").exists()


def test_unreadable_image_is_named(tmp_path):
    images, _ = scene(tmp_path)
    (images / "db" / "broken.png").write_bytes(b"not a png")
    pairs_path = write_pairs_file(tmp_path / "p.txt", [(DB[0], DB[1]), (DB[0], "db/broken.png")])
    with pytest.raises(ImageError, match="db/broken.png"):
        main(fake_conf(), pairs_path, images, tmp_path / "out")
    assert not (tmp_path / "out" / "matches-vmatcher_aachen_p.h5").exists()


def test_pair_key_collision_and_bad_names(tmp_path):
    images = make_scene(tmp_path / "images", ["a/b-c.png", "a-b/c.png", "x.png"])
    pairs_path = write_pairs_file(tmp_path / "p.txt", [("x.png", "a/b-c.png"), ("x.png", "a-b/c.png")])
    with pytest.raises(core.PairsError, match="same HDF5 key"):
        main(fake_conf(), pairs_path, images, tmp_path / "out")
    (tmp_path / "q.txt").write_text("x.png ../x.png")
    with pytest.raises(core.PairsError, match="'..'"):
        main(fake_conf(), tmp_path / "q.txt", images, tmp_path / "out")


def test_main_argument_errors(tmp_path):
    images, pairs_path = scene(tmp_path)
    with pytest.raises(ValueError, match="both features and matches"):
        main(fake_conf(), pairs_path, images, features=tmp_path / "f.h5")
    with pytest.raises(ValueError, match="export_dir"):
        main(fake_conf(), pairs_path, images)
    with pytest.raises(TypeError):
        main(fake_conf(), pairs_path, images, tmp_path, features_ref="not-a-path")
    with pytest.raises(FileNotFoundError, match="Reference feature file"):
        main(fake_conf(), pairs_path, images, tmp_path, features_ref=tmp_path / "none.h5")


def test_anchoring_to_reference_features(tmp_path):
    """features_ref images keep their keypoints (snapped within max_error), are not copied; pairs run flipped."""
    images, pairs_path = scene(tmp_path)
    rng = np.random.default_rng(0)
    ref = tmp_path / "feats-superpoint.h5"
    fixed = {n: rng.uniform(0, 95, (150, 2)).astype(np.float32) for n in DB[:2]}
    with h5py.File(ref, "w") as fd:
        for n, k in fixed.items():
            fd.create_dataset(f"{n}/keypoints", data=k)
            fd.create_dataset(f"{n}/descriptors", data=np.zeros((8, len(k)), np.float32))
    conf = fake_conf("vmatcher_superpoint")
    feats_path, matches_path = main(conf, pairs_path, images, tmp_path / "out", features_ref=ref)
    pairs = core.unique_pairs(core.parse_pairs(pairs_path))
    quantized = [n for n in DB + [BLACK] if n not in fixed]
    check_layout(feats_path, matches_path, pairs, quantized)
    compare_with_reference(feats_path, matches_path, conf, pairs, set(quantized), fixed=fixed)
    # pair (a, b): name0 has fixed keypoints -> flipped call -> its raw keypoints are the lattice side
    k0 = read_raw(matches_path)[names_to_pair(DB[0], DB[1])][0]
    scale = np.array([120, 100]) / np.array([96, 80])
    assert np.allclose(((k0 + 0.5) / scale - 0.5) % 1, 0.5, atol=1e-3)


def test_localization_stage_appends_queries(tmp_path):
    """Aachen step 5: features= and matches= of the SfM stage, max_kps=None; queries in localization mode."""
    images, pairs_path = scene(tmp_path)
    conf = fake_conf()
    feats_path, sfm_matches = main(conf, pairs_path, images, tmp_path / "out")
    with h5py.File(feats_path, "r") as fd:
        db_kps = {n: fd[n]["keypoints"][()] for n in DB + [BLACK]}
    loc = [(q, d) for q in QUERIES for d in DB[:3]]
    loc_path = write_pairs_file(tmp_path / "pairs-loc.txt", loc)
    f2, m2 = main(conf, loc_path, images, tmp_path / "out", features=feats_path, matches=sfm_matches, max_kps=None)
    assert (f2, m2) == (feats_path, sfm_matches)
    sfm_pairs = core.unique_pairs(core.parse_pairs(pairs_path))
    check_layout(feats_path, sfm_matches, sfm_pairs + loc, DB + [BLACK] + QUERIES)
    with h5py.File(feats_path, "r") as fd:
        for n, k in db_kps.items():  # database keypoints untouched
            assert np.array_equal(fd[n]["keypoints"][()], k)
    feats = compare_with_reference(feats_path, sfm_matches, conf, loc, set(QUERIES),
                                   fixed={n: db_kps[n] for n in DB[:3]}, max_kps=None)
    raw = read_raw(sfm_matches)
    q_raw = np.concatenate([raw[names_to_pair(QUERIES[0], d)][0] for d in DB[:3]])
    assert len(feats[QUERIES[0]][0]) == len(np.unique(q_raw, axis=0))  # raw sub-pixel query keypoints


def test_overwrite_requantizes_with_seeds(tmp_path):
    images, pairs_path = scene(tmp_path)
    conf = fake_conf()
    feats_path, matches_path = main(conf, pairs_path, images, tmp_path / "out")
    with h5py.File(feats_path, "r") as fd:
        old = {n: fd[n]["keypoints"][()] for n in DB + [BLACK]}
    calls = FakeDense.calls
    main(conf, pairs_path, images, tmp_path / "out", overwrite=True)
    assert FakeDense.calls > calls
    pairs = core.unique_pairs(core.parse_pairs(pairs_path))
    check_layout_seeded = walk_h5(feats_path)
    assert set(check_layout_seeded) == {f"{n}/{d}" for n in DB + [BLACK] for d in ("keypoints", "score")}
    compare_with_reference(feats_path, matches_path, conf, pairs, set(DB + [BLACK]),
                           seeds={n: k for n, k in old.items() if len(k)})


def test_cli_match(tmp_path, monkeypatch, capsys):
    images, pairs_path = scene(tmp_path)
    import vmatcher_hloc.matching as matching

    monkeypatch.setattr(matching, "get_conf", lambda name: fake_conf(name))
    rc = cli.main(["match", "--images", str(images), "--pairs", str(pairs_path), "--export",
                   str(tmp_path / "out"), "--conf", "vmatcher_inloc", "--max-kps", "100"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "feats_matches-vmatcher_inloc.h5" in out and "matches-vmatcher_inloc_pairs-db.h5" in out
    with h5py.File(tmp_path / "out" / "feats_matches-vmatcher_inloc.h5", "r") as fd:
        assert max(fd[n]["keypoints"].shape[0] for n in DB) == 100
    rc = cli.main(["match", "--images", str(images), "--pairs", str(tmp_path / "missing.txt"), "--export",
                   str(tmp_path / "out")])
    assert rc == 2 and "pairs file not found" in capsys.readouterr().err


def test_a_truncated_matches_file_is_named(tmp_path):
    """What a run killed while writing leaves: h5py's own error names no file; ours names it, and nothing is lost."""
    images, pairs_path = scene(tmp_path)
    features_path, matches_path = main(fake_conf(), pairs_path, images, tmp_path / "out")
    matches_path.write_bytes(matches_path.read_bytes()[:100])
    truncated = matches_path.read_bytes()
    with pytest.raises(HDF5FileError, match=f"{matches_path}: cannot open the HDF5 file"):
        main(fake_conf(), pairs_path, images, tmp_path / "out")
    assert matches_path.read_bytes() == truncated  # left as found, for the user to inspect
    with pytest.raises(HDF5FileError, match="no keypoints for image 'db/nope.png'"):
        get_keypoints(features_path, "db/nope.png")
    with pytest.raises(HDF5FileError, match="nope.h5: HDF5 file not found"):
        get_keypoints(tmp_path / "nope.h5", "db/a.png")


def test_no_room_for_the_copies_fails_before_matching(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    images, pairs_path = scene(tmp_path)
    _, matches_path = main(fake_conf(), pairs_path, images, tmp_path / "out")
    before = matches_path.read_bytes()
    write_pairs_file(tmp_path / "more.txt", [(DB[0], QUERIES[0])])
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(1 << 30, 1 << 30, 1000))
    calls = FakeDense.calls
    with pytest.raises(HDF5FileError, match=f"{tmp_path / 'out'}: 0.0 GiB free"):
        main(fake_conf(), tmp_path / "more.txt", images, tmp_path / "out", matches=matches_path)
    assert FakeDense.calls == calls and matches_path.read_bytes() == before

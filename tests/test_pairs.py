"""Pair generators and the pairs text format."""

from collections import defaultdict

import h5py
import numpy as np
import pycolmap
import pytest

from vmatcher_hloc import cli
from vmatcher_hloc.pairs import (PairsError, covisibility_counts, format_pair, list_images, parse_pairs,
                                 parse_retrieval, pairs_from_covisibility, pairs_from_exhaustive,
                                 pairs_from_retrieval, pairs_from_retrieval_file, pairs_from_sequential, write_pairs)


def test_format_and_round_trip(tmp_path):
    pairs = [("db/1.jpg", "query/q.jpg"), ("a b/c d.png", "x.png"), ("x.png", "y.png")]
    path = tmp_path / "pairs.txt"
    write_pairs(pairs, path)
    text = path.read_bytes()
    assert text == b"db/1.jpg query/q.jpg\na b/c d.png\tx.png\nx.png y.png"  # '\n' joined, no trailing newline
    assert parse_pairs(path) == pairs
    assert parse_retrieval(path) == {"db/1.jpg": ["query/q.jpg"], "a b/c d.png": ["x.png"], "x.png": ["y.png"]}
    (tmp_path / "hloc.txt").write_text("q1 d1\nq1  d2\n\nq2 d1\n")  # hloc file: any whitespace, empty lines
    assert parse_retrieval(tmp_path / "hloc.txt") == {"q1": ["d1", "d2"], "q2": ["d1"]}
    (tmp_path / "bad.txt").write_text("q1 d1\nq 1 d 2")
    with pytest.raises(PairsError, match=r"bad.txt:2: expected two image names"):
        parse_pairs(tmp_path / "bad.txt")
    with pytest.raises(PairsError, match="tab or newline"):
        format_pair("a\tb", "c")
    with pytest.raises(FileNotFoundError):
        parse_pairs(tmp_path / "nope.txt")


def test_exhaustive(tmp_path):
    names = ["a.jpg", "b.jpg", "c.jpg", "d.jpg"]
    out = tmp_path / "p.txt"
    assert pairs_from_exhaustive(out, image_list=names) == [
        ("a.jpg", "b.jpg"), ("a.jpg", "c.jpg"), ("a.jpg", "d.jpg"), ("b.jpg", "c.jpg"), ("b.jpg", "d.jpg"),
        ("c.jpg", "d.jpg")]
    assert len(out.read_text().split("\n")) == 6
    assert pairs_from_exhaustive(out, image_list=["q1", "q2"], ref_list=names[:2]) == [
        ("q1", "a.jpg"), ("q1", "b.jpg"), ("q2", "a.jpg"), ("q2", "b.jpg")]
    # from a folder (recursive, sorted, '/'-separated) and from a features file
    for n in ("z.png", "sub dir/y 1.jpg", "sub dir/x.JPG", "notes.txt"):
        (tmp_path / "img" / n).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "img" / n).write_bytes(b"")
    assert list_images(tmp_path / "img") == ["sub dir/x.JPG", "sub dir/y 1.jpg", "z.png"]
    assert pairs_from_exhaustive(out, image_dir=tmp_path / "img")[0] == ("sub dir/x.JPG", "sub dir/y 1.jpg")
    assert parse_pairs(out)[0] == ("sub dir/x.JPG", "sub dir/y 1.jpg")
    with h5py.File(tmp_path / "f.h5", "w") as fd:
        for n in ("db/2.jpg", "db/1.jpg"):
            fd.create_dataset(f"{n}/keypoints", data=np.zeros((1, 2), np.float32))
    assert pairs_from_exhaustive(out, features=tmp_path / "f.h5") == [("db/1.jpg", "db/2.jpg")]
    lst = tmp_path / "list.txt"
    lst.write_text("# comment\nq1.jpg SIMPLE_RADIAL 1600 1200 1 2 3 4\nq2.jpg\n")
    assert pairs_from_exhaustive(out, image_list=lst, ref_list=["r"]) == [("q1.jpg", "r"), ("q2.jpg", "r")]
    with pytest.raises(ValueError, match="Provide either"):
        pairs_from_exhaustive(out)


def test_sequential_window_and_loop_closure(tmp_path):
    names = [f"{i}.jpg" for i in range(5)]
    out = tmp_path / "seq.txt"
    idx = lambda pairs: [(int(a[0]), int(b[0])) for a, b in pairs]  # noqa: E731
    assert idx(pairs_from_sequential(out, names, window=2)) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4),
                                                                (3, 4)]
    assert idx(pairs_from_sequential(out, names, window=2, loop_closure=True)) == [
        (0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4), (3, 0), (4, 0), (4, 1)]
    assert idx(pairs_from_sequential(out, names, window=10, loop_closure=True)) == idx(
        pairs_from_exhaustive(out, image_list=names))  # a window over the whole loop: each pair once
    # retrieval loop closure: image 5 looks like image 0 (outside the window of 1)
    names = [f"{i}.jpg" for i in range(6)]
    desc = np.eye(6, dtype=np.float32) - 1 / 6  # distinct images: negative similarity (masked, like hloc)
    desc[5] = desc[0] * 0.9 + 0.1 * desc[5]
    with h5py.File(tmp_path / "global.h5", "w") as fd:
        for n, d in zip(names, desc):
            fd.create_dataset(f"{n}/global_descriptor", data=d)
    pairs = idx(pairs_from_sequential(out, names, window=1, descriptors=tmp_path / "global.h5", num_loc=1))
    assert pairs == [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (0, 5)]
    (tmp_path / "ret.txt").write_text("0.jpg 1.jpg\n0.jpg 3.jpg\n2.jpg 5.jpg")
    pairs = idx(pairs_from_sequential(out, names, window=1, retrieval=tmp_path / "ret.txt", num_loc=5))
    assert pairs == [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (0, 3), (2, 5)]
    with pytest.raises(ValueError, match="window"):
        pairs_from_sequential(out, names, window=0)


def write_descriptors(path, descs):
    with h5py.File(path, "w") as fd:
        for n, d in descs.items():
            fd.create_dataset(f"{n}/global_descriptor", data=np.asarray(d, np.float32))


def test_retrieval(tmp_path):
    descs = {"db/1.jpg": [1, 0, 0], "db/2.jpg": [0.8, 0.6, 0], "db/3.jpg": [0, 0, 1], "db/4.jpg": [-1, 0, 0],
             "query/a.jpg": [1, 0.1, 0], "query/b.jpg": [0, 0.1, 0.9]}
    write_descriptors(tmp_path / "g.h5", descs)
    out = tmp_path / "loc.txt"
    pairs = pairs_from_retrieval(tmp_path / "g.h5", out, 2, query_prefix="query", db_prefix="db")
    assert pairs == [("query/a.jpg", "db/1.jpg"), ("query/a.jpg", "db/2.jpg"), ("query/b.jpg", "db/3.jpg"),
                     ("query/b.jpg", "db/2.jpg")]
    # more than available, negative similarities dropped, self-pairs masked (no prefixes: everything is db)
    pairs = pairs_from_retrieval(tmp_path / "g.h5", out, 10, query_list=["db/4.jpg"])
    assert pairs == [("db/4.jpg", "db/3.jpg"), ("db/4.jpg", "query/b.jpg")]  # score 0 kept, < 0 dropped
    pairs = pairs_from_retrieval(tmp_path / "g.h5", out, 2, query_list=["db/1.jpg"])
    assert pairs == [("db/1.jpg", "query/a.jpg"), ("db/1.jpg", "db/2.jpg")]
    with pytest.raises(PairsError, match="prefix"):
        pairs_from_retrieval(tmp_path / "g.h5", out, 2, query_prefix="nope")
    # database names from a COLMAP model
    rec = tiny_reconstruction([("db/1.jpg", []), ("db/3.jpg", [])])
    (tmp_path / "model").mkdir()
    rec.write(str(tmp_path / "model"))
    pairs = pairs_from_retrieval(tmp_path / "g.h5", out, 5, query_prefix="query", db_model=tmp_path / "model")
    assert pairs == [("query/a.jpg", "db/1.jpg"), ("query/a.jpg", "db/3.jpg"), ("query/b.jpg", "db/3.jpg"),
                     ("query/b.jpg", "db/1.jpg")]
    # top-k of a ranked retrieval file (e.g. hloc's shipped NetVLAD pairs)
    (tmp_path / "netvlad.txt").write_text("q1 d1\nq1 d2\nq1 d3\nq2 d9\nq2 d8")
    assert pairs_from_retrieval_file(tmp_path / "netvlad.txt", out, 2) == [("q1", "d1"), ("q1", "d2"),
                                                                          ("q2", "d9"), ("q2", "d8")]


def tiny_reconstruction(images, tracks=()):
    """A pycolmap Reconstruction: ``images`` = [(name, keypoints)], ``tracks`` = [[(image_id, point2D_idx), ...]]."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=100, height=80,
                                                    params=[100, 50, 40], camera_id=1))
    for i, (name, kps) in enumerate(images, 1):
        kps = np.asarray(kps, np.float64).reshape(-1, 2)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, keypoints=kps, camera_id=1, image_id=i),
                                         pycolmap.Rigid3d())
    for track in tracks:
        t = pycolmap.Track()
        for image_id, idx in track:
            t.add_element(image_id, idx)
        rec.add_point3D(np.random.default_rng(len(track)).normal(size=3), t)
    return rec


def hloc_covisibility(rec, num_matched):
    """hloc's pairs_from_covisibility loop (dict counting), on a pycolmap model."""
    out = {}
    for image_id in sorted(rec.images):
        image = rec.images[image_id]
        covis = defaultdict(int)
        for p2d in image.points2D:
            if p2d.has_point3D():
                for el in rec.points3D[p2d.point3D_id].track.elements:
                    if el.image_id != image_id:
                        covis[el.image_id] += 1
        out[image.name] = sorted(((-c, i) for i, c in covis.items()))[:num_matched]
    return out


def test_covisibility(tmp_path):
    rng = np.random.default_rng(0)
    n_img, n_kp = 6, 40
    images = [(f"seq/{i}.jpg" if i != 3 else "other dir/3 x.jpg", rng.uniform(0, 80, (n_kp, 2))) for i in range(n_img)]
    images.append(("lonely.jpg", rng.uniform(0, 80, (5, 2))))  # no 3D points -> skipped
    tracks, used = [], defaultdict(int)
    for _ in range(60):  # points seen by 2-4 of the first 6 images, neighbours more often
        start = int(rng.integers(0, n_img))
        members = sorted({(start + int(k)) % n_img for k in rng.integers(0, 3, size=int(rng.integers(2, 5)))})
        if len(members) < 2:
            continue
        tracks.append([(m + 1, used[m]) for m in members])
        for m in members:
            used[m] += 1
    rec = tiny_reconstruction(images, tracks)
    (tmp_path / "sfm").mkdir()
    rec.write(str(tmp_path / "sfm"))
    out = tmp_path / "covis.txt"
    pairs = pairs_from_covisibility(tmp_path / "sfm", out, num_matched=3)
    ref = hloc_covisibility(pycolmap.Reconstruction(str(tmp_path / "sfm")), 3)
    got = defaultdict(list)
    for a, b in pairs:
        got[a].append(b)
    assert "lonely.jpg" not in got and ref["lonely.jpg"] == []
    rec2 = pycolmap.Reconstruction(str(tmp_path / "sfm"))
    id_of = {img.name: i for i, img in rec2.images.items()}
    for name, top in ref.items():
        if not top:
            continue
        assert [id_of[b] for b in got[name]] == [i for _, i in top], name  # same images, same order
    assert list(got) == [n for n in (rec2.images[i].name for i in sorted(rec2.images)) if ref[n]]
    assert parse_pairs(out) == pairs  # names with spaces survive the text file
    ids, names, covis = covisibility_counts(rec2)
    assert covis.diagonal().sum() == 0 and (covis != covis.T).nnz == 0
    with pytest.raises(FileNotFoundError):
        pairs_from_covisibility(tmp_path / "none", out, 3)


def test_pairs_cli(tmp_path, capsys):
    lst = tmp_path / "list.txt"
    lst.write_text("a.jpg\nb.jpg\nc.jpg")
    assert cli.main(["pairs", "exhaustive", "--image-list", str(lst), "--output", str(tmp_path / "e.txt")]) == 0
    assert parse_pairs(tmp_path / "e.txt") == [("a.jpg", "b.jpg"), ("a.jpg", "c.jpg"), ("b.jpg", "c.jpg")]
    assert cli.main(["pairs", "sequential", "--image-list", str(lst), "--window", "1", "--loop-closure",
                     "--output", str(tmp_path / "s.txt")]) == 0
    assert parse_pairs(tmp_path / "s.txt") == [("a.jpg", "b.jpg"), ("b.jpg", "c.jpg"), ("c.jpg", "a.jpg")]
    (tmp_path / "r.txt").write_text("q a\nq b\nq c")
    assert cli.main(["pairs", "retrieval", "--retrieval", str(tmp_path / "r.txt"), "--num-matched", "2",
                     "--output", str(tmp_path / "k.txt")]) == 0
    assert parse_pairs(tmp_path / "k.txt") == [("q", "a"), ("q", "b")]
    assert cli.main(["pairs", "covisibility", "--model", str(tmp_path / "none"), "--num-matched", "2",
                     "--output", str(tmp_path / "c.txt")]) == 2
    assert "COLMAP model not found" in capsys.readouterr().err

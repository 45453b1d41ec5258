"""Built-in global descriptors (vmatcher_hloc.retrieval): hloc layout, resume, normalisation, top-K pairs."""

import cv2
import h5py
import numpy as np
import pytest

from vmatcher_hloc import load_model
from vmatcher_hloc import retrieval as R
from vmatcher_hloc.errors import ImageError
from vmatcher_hloc.h5io import names_with_dataset
from vmatcher_hloc.pairs import pairs_from_retrieval, parse_pairs, parse_retrieval

skimage_data = pytest.importorskip("skimage.data")


def _gray(photo: str) -> np.ndarray:
    image = getattr(skimage_data, photo)()
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def _siblings(image: np.ndarray, size: int = 320) -> tuple[np.ndarray, np.ndarray]:
    """Two overlapping views of one photo: a crop of its left part, and its right part rotated and zoomed."""
    h, w = image.shape
    a = image[: int(0.85 * h), : int(0.8 * w)]
    m = cv2.getRotationMatrix2D((w / 2, h / 2), 12.0, 1.15)
    b = cv2.warpAffine(image, m, (w, h), borderMode=cv2.BORDER_REFLECT)[int(0.1 * h):, int(0.2 * w):]
    return tuple(cv2.resize(v, (size, int(size * v.shape[0] / v.shape[1])), interpolation=cv2.INTER_AREA)
                 for v in (a, b))


def _write_views(folder, photos, small: bool = False) -> list[str]:
    names = []
    for photo in photos:
        for i, view in enumerate(_siblings(_gray(photo), 96 if small else 320)):
            name = f"{photo}/{i}.png"
            (folder / photo).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(folder / name), view)
            names.append(name)
    return names


@pytest.fixture(scope="module")
def random_matcher():
    return load_model("T", weights="random", device="cpu")


def test_layout_normalisation_resume_and_overwrite(tmp_path, random_matcher, monkeypatch):
    names = _write_views(tmp_path / "images", ["astronaut", "coffee"], small=True)
    out = tmp_path / "global.h5"
    assert R.compute_global_descriptors(random_matcher, tmp_path / "images", names[:3], out, resize_max=96,
                                        progress=False) == out
    with h5py.File(out, "r") as fd:
        assert sorted(fd["astronaut"].keys()) == ["0.png", "1.png"]
        assert list(fd["astronaut/0.png"].keys()) == ["global_descriptor"]
        descs = {n: fd[n]["global_descriptor"][()] for n in names[:3]}
    for d in descs.values():
        assert d.dtype == np.float32 and d.shape == (256,) and np.isfinite(d).all()
        assert abs(np.linalg.norm(d) - 1) < 1e-5
    assert not np.allclose(descs[names[0]], descs[names[2]])

    calls = []
    real = R.local_features
    monkeypatch.setattr(R, "local_features", lambda m, t, s: calls.append(t.shape) or real(m, t, s))
    R.compute_global_descriptors(random_matcher, tmp_path / "images", names, out, resize_max=96, progress=False)
    assert len(calls) == 1  # only the 4th image: the others are resumed
    with h5py.File(out, "r") as fd:
        assert np.array_equal(fd[names[0]]["global_descriptor"][()], descs[names[0]])
        assert set(names_with_dataset(out, "global_descriptor")) == set(names)
    R.compute_global_descriptors(random_matcher, tmp_path / "images", names[:2], out, resize_max=96,
                                 overwrite=True, progress=False)
    assert len(calls) == 3 and names_with_dataset(out, "global_descriptor") == sorted(names[:2])

    # the same pooling of the same tensor, computed directly
    from vmatcher_hloc.images import load_and_preprocess
    tensor = load_and_preprocess(tmp_path / "images" / names[0], 96).tensor
    np.testing.assert_allclose(R.describe(random_matcher, tensor), descs[names[0]], atol=1e-6)


def test_refuses_to_mix_settings_and_names_the_bad_image(tmp_path, random_matcher):
    names = _write_views(tmp_path / "images", ["chelsea"], small=True)
    out = tmp_path / "global.h5"
    R.compute_global_descriptors(random_matcher, tmp_path / "images", names, out, resize_max=96, progress=False)
    with pytest.raises(R.RetrievalError, match="overwrite=True"):
        R.compute_global_descriptors(random_matcher, tmp_path / "images", names, out, resize_max=64, progress=False)
    netvlad = tmp_path / "netvlad.h5"  # an hloc file: no vmatcher settings recorded
    with h5py.File(netvlad, "w") as fd:
        fd.create_dataset("chelsea/0.png/global_descriptor", data=np.ones(4096, np.float32) / 64)
    with pytest.raises(R.RetrievalError, match="another tool"):
        R.compute_global_descriptors(random_matcher, tmp_path / "images", names, netvlad, progress=False)
    with pytest.raises(ImageError, match="missing.png"):
        R.compute_global_descriptors(random_matcher, tmp_path / "images", names + ["missing.png"], out,
                                     resize_max=96, progress=False)
    assert names_with_dataset(out, "global_descriptor") == sorted(names)  # what was done is kept
    with pytest.raises(ValueError, match="unknown pooling"):
        R.compute_global_descriptors(random_matcher, tmp_path / "images", names, out, pooling="netvlad")


def test_pairs_from_global_symmetric_dedup_no_self(tmp_path):
    # a-b close, c-d close, e nearest to d; each image's top-1 united: {a-b, c-d, d-e}
    vecs = {"a": [1, 0.1, 0], "b": [1, 0.2, 0], "c": [0, 1, 0.1], "d": [0, 1, 0.2], "e": [0, 0.6, 1]}
    path = tmp_path / "global.h5"
    with h5py.File(path, "w") as fd:
        for n, v in vecs.items():
            v = np.float32(v)
            fd.create_dataset(f"{n}/global_descriptor", data=v / np.linalg.norm(v))
    pairs = R.pairs_from_global(path, tmp_path / "pairs.txt", 1)
    assert pairs == [("a", "b"), ("c", "d"), ("e", "d")]
    assert parse_pairs(tmp_path / "pairs.txt") == pairs
    pairs = R.pairs_from_global(path, tmp_path / "pairs.txt", 2)
    keys = [tuple(sorted(p)) for p in pairs]
    assert len(keys) == len(set(keys)) and all(a != b for a, b in keys)
    assert set(keys) >= {("a", "b"), ("c", "d"), ("d", "e")} and len(keys) <= 5 * 2
    assert R.pairs_from_global(path, tmp_path / "p.txt", 10, names=["a", "c", "e"]) == [
        ("a", "c"), ("a", "e"), ("c", "e")]
    with pytest.raises(ValueError, match="num_matched"):
        R.pairs_from_global(path, tmp_path / "p.txt", 0)


@pytest.mark.slow
def test_shipped_weights_retrieve_each_views_sibling(tmp_path):
    matcher = load_model("T", weights="shipped", device="cpu")
    # 5 photos: random weights rank only ~half of the siblings first, the mean pooling 9 of 10
    names = _write_views(tmp_path / "images", ["astronaut", "coffee", "rocket", "chelsea", "camera"])
    out = R.compute_global_descriptors(matcher, tmp_path / "images", names, tmp_path / "global.h5",
                                       resize_max=320, progress=False)
    pairs_from_retrieval(out, tmp_path / "top1.txt", 1)  # the file is hloc's layout
    top1 = {q: r[0] for q, r in parse_retrieval(tmp_path / "top1.txt").items()}
    sibling = {n: n.replace("/0.png", "/1.png") if n.endswith("/0.png") else n.replace("/1.png", "/0.png")
               for n in names}
    assert top1 == sibling
    pairs = R.pairs_from_global(out, tmp_path / "pairs.txt", 1)
    assert {tuple(sorted(p)) for p in pairs} == {tuple(sorted((n, sibling[n]))) for n in names}

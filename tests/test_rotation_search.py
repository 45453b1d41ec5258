"""Test-time rotation search: exact quarter turns and keypoint mapping, the choice of turn, and its plumbing
(``load_model``, the hloc conf and dense pass, the resume fingerprint, the CLI)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

import vmatcher_hloc
from vmatcher_hloc import cli
from vmatcher_hloc.api import Matcher
from vmatcher_hloc.h5io import Staging, names_to_pair
from vmatcher_hloc.matching import dense, get_conf
from vmatcher_hloc.matching.core import fingerprint
from vmatcher_hloc.rotation import (MIN_INLIERS, inside, parse_rotations, rotate_image, select_rotation,
                                    turned_size, unrotate_keypoints)

from tests.helpers import FIXTURES

T_CKPT = FIXTURES / "parity_T" / "vmatcher_T_random.ckpt"
SEARCH = [0, 90, 180, 270]


def turn_points(points: np.ndarray, quarters: int, size: tuple[int, int]) -> np.ndarray:
    """Where ``np.rot90(image, quarters)`` puts the pixel-centre coordinates ``points`` of the (H, W) image:
    one quarter turn sends (x, y) to (y, W - 1 - x), the index arithmetic of ``np.rot90``."""
    (h, w), (x, y) = size, (points[:, 0].astype(np.float64), points[:, 1].astype(np.float64))
    for _ in range(quarters % 4):
        x, y, h, w = y, w - 1 - x, w, h
    return np.stack([x, y], -1)


# ---------------------------------------------------------------------------------------------------------------
# an oracle matcher: labelled 4-pixel blobs, matched by label, only when the two images are upright to each other

def marker_image(h: int = 96, w: int = 128, n: int = 40, seed: int = 0) -> np.ndarray:
    """uint8 image of ``n`` L-shaped blobs labelled 1..n (centroids at quarter-pixel offsets), one per 16 px cell."""
    rng = np.random.default_rng(seed)
    image = np.zeros((h, w), np.uint8)
    cells = rng.permutation((h // 16) * (w // 16))[:n]
    for label, cell in enumerate(cells, start=1):
        y, x = 16 * (cell // (w // 16)) + rng.integers(2, 12), 16 * (cell % (w // 16)) + rng.integers(2, 12)
        blob = np.array([[0, 0], [1, 0], [2, 0], [0, 1]])[:, ::rng.choice([1, -1])] * rng.choice([1, -1])
        image[y + blob[:, 1], x + blob[:, 0]] = label
    return image


def centroids(image: torch.Tensor, n: int = 40) -> torch.Tensor:
    """(n, 2) centroids of labels 1..n of a (1, 1, H, W) image in [0, 1] (label / 255); NaN where absent."""
    labels = (image[0, 0] * 255).round().long()
    ys, xs = torch.meshgrid(torch.arange(labels.shape[0]), torch.arange(labels.shape[1]), indexing="ij")
    count = torch.bincount(labels.flatten(), minlength=n + 1).float()
    sums = [torch.bincount(labels.flatten(), v.flatten().float(), minlength=n + 1) for v in (xs, ys)]
    return (torch.stack(sums, -1) / count[:, None])[1:n + 1]


class UprightOracle:
    """Stands in for ``Matcher.forward``: a match per label found within 1 px in both images (so only the turn
    that makes the images upright to each other yields matches); counts its calls."""

    def __init__(self):
        self.calls = 0

    def __call__(self, image0: torch.Tensor, image1: torch.Tensor, return_conf_matrix: bool = True) -> dict:
        self.calls += 1
        c0, c1 = centroids(image0), centroids(image1)
        keep = torch.zeros(len(c0), dtype=torch.bool)
        if image0.shape == image1.shape:
            keep = (c0 - c1).norm(dim=1) < 1.0  # NaN (absent) compares False
        return {"mkpts0_f": c0[keep], "mkpts1_f": c1[keep], "mconf": torch.ones(int(keep.sum()))}


@pytest.fixture(scope="module")
def random_t():
    return vmatcher_hloc.load_model("T", weights=T_CKPT, precision="fp32", device="cpu")


def with_rotations(matcher: Matcher, rotations) -> Matcher:
    return Matcher(matcher.net, matcher.device, matcher.precision, matcher.variant, matcher.weights, rotations)


def as_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image) / 255.0).float()[None, None]


# ---------------------------------------------------------------------------------------------------------------
# turns, mapping back, choice

def test_parse_rotations() -> None:
    assert parse_rotations(None) == parse_rotations([]) == parse_rotations([0]) == (0,)
    assert parse_rotations([270, 0, -90, 90.0, 180, 360]) == (0, 90, 180, 270)  # normalised, deduplicated
    assert parse_rotations([180, 90]) == (180, 90)  # without 0 the first given angle is the fallback
    assert parse_rotations([0, 45.0, -45, 22.5, 405]) == (0, 22.5, 45, 315)  # any angle; ints where integral
    assert all(isinstance(a, int) for a in parse_rotations(np.arange(0.0, 360.0, 45.0)))
    for bad in ([float("nan")], [0, float("inf")]):
        with pytest.raises(ValueError, match="not a finite angle"):
            parse_rotations(bad)
    with pytest.raises(ValueError, match="not an angle"):
        parse_rotations(["90"])


@pytest.mark.parametrize("quarters", [0, 1, 2, 3])
def test_turn_and_map_back_are_exact(quarters: int) -> None:
    """Every pixel centre of the turned (H != W) image maps back onto the pixel of the image it came from,
    and sub-pixel points map back to exactly where ``np.rot90`` moved them from."""
    h, w = 24, 40
    image = torch.arange(h * w, dtype=torch.float32).reshape(1, 1, h, w)
    turned = rotate_image(image, 90 * quarters)
    assert torch.equal(turned[0, 0], torch.from_numpy(np.rot90(image[0, 0].numpy(), quarters).copy()))
    ys, xs = torch.meshgrid(torch.arange(turned.shape[-2]), torch.arange(turned.shape[-1]), indexing="ij")
    grid = torch.stack([xs.flatten(), ys.flatten()], -1).float()
    back = unrotate_keypoints(grid, 90 * quarters, (h, w))
    assert torch.equal(back, back.round())
    assert torch.equal(image[0, 0][back[:, 1].long(), back[:, 0].long()], turned[0, 0].flatten())
    points = np.array([[0.25, 0.75], [17.5, 3.125], [39.0, 23.0], [-0.5, -0.5]], np.float32)
    moved = torch.from_numpy(turn_points(points, quarters, (h, w)).astype(np.float32))
    assert torch.equal(unrotate_keypoints(moved, 90 * quarters, (h, w)), torch.from_numpy(points))


@pytest.mark.parametrize("angle", [45, 135, 30, 292.5])
def test_resampled_turn_maps_points_back(angle: float) -> None:
    """A resampled turn (not a quarter turn): the canvas holds the whole turned image (sides multiples of 8);
    a blob's centroid in the turned image maps back to its centroid in the original within 0.05 px, as OpenCV's
    rotation about the centres predicts; the canvas's corners map back outside the image."""
    h, w = 48, 80
    turned_h, turned_w = turned_size((h, w), angle)
    rad = np.radians(angle)
    assert turned_h % 8 == 0 and turned_w % 8 == 0
    assert turned_w >= w * abs(np.cos(rad)) + h * abs(np.sin(rad)) > turned_w - 8
    ys, xs = np.mgrid[0:h, 0:w]
    for cy, cx in ((20.3, 31.7), (5.5, 70.25), (40.0, 8.0)):
        blob = np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * 2.0 ** 2)).astype(np.float32)
        turned = rotate_image(torch.from_numpy(blob)[None, None], angle)[0, 0].numpy()
        assert turned.shape == (turned_h, turned_w)
        ty, tx = np.mgrid[0:turned_h, 0:turned_w]
        centroid = torch.tensor([[(turned * tx).sum() / turned.sum(), (turned * ty).sum() / turned.sum()]])
        back = unrotate_keypoints(centroid, angle, (h, w))[0].numpy()
        assert np.abs(back - [cx, cy]).max() < 0.05, (angle, back, (cx, cy))
        # OpenCV: the same turn about the two centres (its angle is counter-clockwise as displayed too)
        m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle, 1.0)
        m[:, 2] += [(turned_w - w) / 2, (turned_h - h) / 2]
        assert np.abs(m @ [cx, cy, 1.0] - centroid[0].numpy()).max() < 0.05
    corners = torch.tensor([[0.0, 0.0], [turned_w - 1.0, 0.0], [0.0, turned_h - 1.0]])
    assert not inside(unrotate_keypoints(corners, angle, (h, w)), (h, w)).any()
    assert inside(unrotate_keypoints(torch.tensor([[(turned_w - 1) / 2, (turned_h - 1) / 2]]), angle, (h, w)),
                  (h, w)).all()


def test_resampled_search_drops_keypoints_off_image1(random_t, monkeypatch) -> None:
    """With a resampled angle in the search, matches on the canvas outside image1 are dropped, together with
    their keypoints0 and scores."""
    matcher = with_rotations(random_t, [0, 45])
    h, w = 48, 64
    seen = []

    def forward(image0, image1, return_conf_matrix=True):
        seen.append(tuple(image1.shape[-2:]))
        th, tw = image1.shape[-2:]
        k1 = torch.tensor([[tw / 2, th / 2], [0.0, 0.0], [tw - 1.0, th - 1.0]])  # the centre and two corners
        return {"mkpts0_f": torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]), "mkpts1_f": k1,
                "mconf": torch.tensor([0.9, 0.8, 0.7])}

    monkeypatch.setattr(matcher, "forward", forward)
    turned = matcher._match_turned(torch.zeros(1, 1, h, w), torch.zeros(1, 1, h, w), 45)
    assert seen == [turned_size((h, w), 45)] and seen[0] != (h, w)
    assert turned["keypoints0"].tolist() == [[1.0, 1.0]] and turned["scores"].tolist() == pytest.approx([0.9])


def test_select_rotation_ties_and_low_counts_fall_back() -> None:
    assert select_rotation([10, 400, 35, 30]) == 1
    assert select_rotation([300, 400, 400, 10]) == 0  # tie at the top
    assert select_rotation([0, MIN_INLIERS - 1, 3, 0]) == 0  # nothing convincing
    assert select_rotation([MIN_INLIERS, MIN_INLIERS + 1]) == 1
    assert select_rotation([0, 0, 0, 0]) == 0


@pytest.mark.parametrize("quarters", [1, 2, 3])
def test_search_picks_the_turn_and_maps_keypoints_back_exactly(random_t, monkeypatch, quarters: int) -> None:
    """Oracle matcher on labelled blobs: image1 is image0 turned by quarters * 90 deg, so turning it back,
    by (-quarters * 90) % 360, wins; its keypoints are exactly the blob centroids in image1's own pixels."""
    image0 = marker_image()
    image1 = np.rot90(image0, quarters)
    matcher, oracle = with_rotations(random_t, SEARCH), UprightOracle()
    monkeypatch.setattr(matcher, "forward", oracle)
    pred = matcher.match_tensors(as_tensor(image0), as_tensor(image1))
    assert pred["rotation"] == (-90 * quarters) % 360 and oracle.calls == 4  # one forward per angle
    assert len(pred["keypoints0"]) == 40
    assert torch.equal(pred["keypoints0"], centroids(as_tensor(image0)))
    assert torch.equal(pred["keypoints1"], centroids(as_tensor(image1)))  # mapped back, exactly
    expected = turn_points(pred["keypoints0"].numpy(), quarters, image0.shape)
    assert np.array_equal(pred["keypoints1"].numpy(), expected.astype(np.float32))

    out = matcher.match(image0, image1)  # Matcher.match goes through the same search
    assert out["rotation"] == pred["rotation"] and np.array_equal(out["keypoints1"], pred["keypoints1"].numpy())


def test_upright_pair_keeps_rotation_zero(random_t, monkeypatch) -> None:
    matcher = with_rotations(random_t, SEARCH)
    monkeypatch.setattr(matcher, "forward", UprightOracle())
    image = marker_image(seed=1)
    pred = matcher.match_tensors(as_tensor(image), as_tensor(image))
    assert pred["rotation"] == 0 and len(pred["scores"]) == 40
    off = with_rotations(random_t, None)
    oracle = UprightOracle()
    monkeypatch.setattr(off, "forward", oracle)
    assert off.match_tensors(as_tensor(image), as_tensor(np.rot90(image, 2)))["rotation"] == 0 and oracle.calls == 1


def test_load_model_normalises_angles() -> None:
    with pytest.raises(ValueError, match="not a finite angle"):
        vmatcher_hloc.load_model("T", weights=T_CKPT, device="cpu", rotations=[0, float("nan")])
    assert vmatcher_hloc.load_model("T", weights=T_CKPT, device="cpu", rotations=[0, -45]).rotations == (0, 315)
    assert vmatcher_hloc.load_model("T", weights=T_CKPT, device="cpu", rotations=[0, -90]).rotations == (0, 270)
    assert "rotations=[0, 270]" in repr(vmatcher_hloc.load_model("T", weights=T_CKPT, device="cpu",
                                                                 rotations=[-90, 0]))


# ---------------------------------------------------------------------------------------------------------------
# the shipped weights on a photo against its turned copies

@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    from skimage.data import astronaut

    gray = cv2.cvtColor(astronaut(), cv2.COLOR_RGB2GRAY)[64:448]  # 384 x 512, 4:3
    return cv2.resize(gray, (320, 240), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def shipped():
    return vmatcher_hloc.load_model("T", weights="shipped", device="cpu", precision="fp32", rotations=SEARCH)


def errors_to_truth(out: dict, quarters: int, size: tuple[int, int]) -> np.ndarray:
    return np.linalg.norm(out["keypoints1"] - turn_points(out["keypoints0"], quarters, size), axis=1)


@pytest.mark.slow
@pytest.mark.parametrize("quarters", [1, 2, 3])
def test_shipped_weights_find_the_turn(shipped, photo, quarters: int) -> None:
    out = shipped.match(photo, np.rot90(photo, quarters))
    err = errors_to_truth(out, quarters, photo.shape)
    assert out["rotation"] == (-90 * quarters) % 360
    assert len(err) > 500 and np.median(err) < 2.0 and np.mean(err < 3.0) > 0.95


@pytest.mark.slow
def test_shipped_weights_find_a_resampled_turn(shipped, photo) -> None:
    """image1 is the photo turned by 135 deg (OpenCV, into its bounding canvas): the quarter-turn search leaves
    45 deg, the 45-degree search finds the turn back (225) and its keypoints map onto image0's."""
    h, w = photo.shape
    m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 135, 1.0)
    size = int(np.ceil(w * abs(m[0, 0]) + h * abs(m[0, 1])))
    m[:, 2] += [(size - w) / 2, (size - h) / 2]
    image1 = cv2.warpAffine(photo, m, (size, size), flags=cv2.INTER_LINEAR)
    out = with_rotations(shipped, list(range(0, 360, 45))).match(photo, image1)
    truth = cv2.transform(out["keypoints0"][None].astype(np.float64), m)[0]
    err = np.linalg.norm(out["keypoints1"] - truth, axis=1)
    assert out["rotation"] == 225
    assert len(err) > 300 and np.median(err) < 2.0 and np.mean(err < 3.0) > 0.9


@pytest.mark.slow
def test_shipped_weights_fail_upside_down_without_search(shipped, photo) -> None:
    out = with_rotations(shipped, None).match(photo, np.rot90(photo, 2))
    correct = int((errors_to_truth(out, 2, photo.shape) < 3.0).sum())
    assert out["rotation"] == 0 and correct < 20 and correct < 0.1 * len(out["scores"])


# ---------------------------------------------------------------------------------------------------------------
# plumbing: hloc conf and dense pass, fingerprint, CLI

def test_conf_reaches_the_model_and_the_dense_pass_turns(tmp_path, monkeypatch, caplog) -> None:
    """``model.rotations`` reaches the Matcher; hloc's dense pass goes through the same search and reports the
    turn of hloc's image1 (VMatcher runs the pair swapped); keypoints come back in each image's own pixels."""
    assert "rotations" in get_conf("vmatcher")["model"] and get_conf("vmatcher")["model"]["rotations"] is None
    model = dense.VMatcherDense({"name": "vmatcher", "variant": "T", "weights": str(T_CKPT), "device": "cpu",
                                 "rotations": [180, 0, 90, 270]})
    assert model.matcher.rotations == (0, 90, 180, 270)
    monkeypatch.setattr(model.matcher, "forward", UprightOracle())
    image0 = marker_image(seed=2)
    image1 = np.rot90(image0, 1)
    pred = model({"image0": as_tensor(image0), "image1": as_tensor(image1)})
    assert pred["rotation"] == 270  # image1 turned by 270 deg is upright to image0, as Matcher.match reports
    assert torch.equal(pred["keypoints0"], centroids(as_tensor(image0)))
    assert torch.equal(pred["keypoints1"], centroids(as_tensor(image1)))

    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), image0)
    cv2.imwrite(str(images / "b.png"), np.ascontiguousarray(image1))
    conf = get_conf("vmatcher")
    conf["model"].update(variant="T", weights=str(T_CKPT), device="cpu", rotations=SEARCH)
    monkeypatch.setitem(dense.MATCHERS, "vmatcher", lambda c: model)
    staging = Staging(tmp_path / "m.h5", fingerprint(conf, images)).open()
    with caplog.at_level("INFO", logger="vmatcher_hloc.matching.dense"):
        dense.run_dense(conf, [("a.png", "b.png")], images, staging, progress=False)
    k0, k1, _ = staging.read(names_to_pair("a.png", "b.png"))
    staging.close()
    assert np.array_equal(k0, centroids(as_tensor(image0)).numpy())
    assert np.array_equal(k1, centroids(as_tensor(image1)).numpy())
    assert "Rotation search: 1 of 1 pairs" in caplog.text


def test_fingerprint_follows_rotations(tmp_path) -> None:
    conf = get_conf("vmatcher")
    off = fingerprint(conf, tmp_path)
    legacy = get_conf("vmatcher")
    del legacy["model"]["rotations"]  # a conf written before the key existed
    del legacy["model"]["backbone_cache_mb"]  # (speed only: never part of the fingerprint)
    variants = {}
    for rotations in (None, [0], [0, 90, 180, 270], [270, 180, 90, 0, -90], [0, 180]):
        conf["model"]["rotations"] = rotations
        variants[str(rotations)] = fingerprint(conf, tmp_path)
    assert fingerprint(legacy, tmp_path) == off == variants["None"] == variants["[0]"]
    assert variants["[0, 90, 180, 270]"] == variants["[270, 180, 90, 0, -90]"] != off
    assert variants["[0, 180]"] not in (off, variants["[0, 90, 180, 270]"])
    conf["model"]["rotations"] = [0, 45.0, -45]
    resampled = fingerprint(conf, tmp_path)
    conf["model"]["rotations"] = [315, 45, 0]
    assert fingerprint(conf, tmp_path) == resampled not in (off, variants["[0, 90, 180, 270]"])
    conf["model"]["rotations"] = [float("nan")]
    with pytest.raises(ValueError, match="not a finite angle"):
        fingerprint(conf, tmp_path)

    # staged pairs of a run with the search off are not resumed by a run with it on
    key = names_to_pair("a.png", "b.png")
    staging = Staging(tmp_path / "m.h5", off).open()
    staging.add(key, np.zeros((1, 2), np.float32), np.zeros((1, 2), np.float32), np.ones(1, np.float32), False)
    staging.flush()
    staging.close()
    assert key in Staging(tmp_path / "m.h5", off).open()
    assert key not in Staging(tmp_path / "m.h5", variants["[0, 90, 180, 270]"]).open()


def test_cli_rotations_reach_match_and_map(monkeypatch, tmp_path) -> None:
    import vmatcher_hloc.matching as matching
    from vmatcher_hloc.sfm import mapping

    seen = {}

    def fake_main(conf, *args, **kwargs):
        seen["match"] = conf["model"]["rotations"]
        return tmp_path / "f.h5", tmp_path / "m.h5"

    monkeypatch.setattr(matching, "main", fake_main)
    assert cli.main(["match", "--images", str(tmp_path), "--pairs", "p.txt", "--export", str(tmp_path),
                     "--rotations", "0", "90", "180", "270"]) == 0
    assert seen["match"] == [0, 90, 180, 270]

    class Stop(Exception):
        pass

    def fake_match_dense(conf, *args, **kwargs):
        seen["map"] = conf["model"]["rotations"]
        raise Stop

    images = tmp_path / "images"
    images.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(images / name), marker_image())
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    monkeypatch.setattr(mapping, "match_dense", fake_match_dense)
    with pytest.raises(Stop):
        cli.main(["map", "--images", str(images), "--outputs", str(tmp_path / "out"),
                  "--pairs", str(tmp_path / "pairs.txt"), "--rotations", "0", "180"])
    assert seen["map"] == [0, 180]
    assert cli.build_parser().parse_args(["map", "--images", "x", "--outputs", "y"]).rotations is None


def test_cli_match_pair_rotations(tmp_path, capsys) -> None:
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), cv2.resize(marker_image(), (160, 120)))
    out = tmp_path / "m.json"
    code = cli.main(["match-pair", str(image), str(image), "--weights", str(T_CKPT), "--precision", "fp32",
                     "--device", "cpu", "--rotations", "0", "180", "--json", str(out)])
    assert code == 0 and json.loads(out.read_text())["rotation"] in (0, 180)
    capsys.readouterr()
    code = cli.main(["match-pair", str(image), str(image), "--weights", str(T_CKPT), "--rotations", "0", "nan"])
    assert code == 2 and "nan is not a finite angle" in capsys.readouterr().err
    assert cli.build_parser().parse_args(["match-pair", "a", "b", "--rotations", "0", "45", "22.5"]).rotations \
        == [0, 45, 22.5]


def test_cli_eval_rotations_reach_the_matcher(tmp_path) -> None:
    out = tmp_path / "out"
    code = cli.main(["eval", "homography-folder", "--images", "skimage:coffee", "--pairs", "1", "--size", "64",
                     "--variant", "T", "--weights", "random", "--precision", "fp32", "--device", "cpu",
                     "--estimators", "opencv", "--warmup", "0", "--baseline", "none", "--rotations", "0", "180",
                     "--output", str(out)])
    assert code == 0
    data = json.loads((out / "results.json").read_text())
    assert set(data["summary"]) == {"VMatcher-T-rot"} and "rotations=[0, 180]" in data["settings"]["model"]
    code = cli.main(["eval", "homography-folder", "--images", "skimage:coffee", "--output", str(out),
                     "--rotations", "30"])
    assert code == 2

"""Public API, input handling, error messages and the match-pair / demo CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

import vmatcher_hloc
from vmatcher_hloc import cli
from vmatcher_hloc.api import resolve_precision
from vmatcher_hloc.demo import disparity_errors
from vmatcher_hloc.errors import CheckpointError, ImageError
from vmatcher_hloc.images import load_and_preprocess, load_gray255, to_original

from tests.helpers import FIXTURES

T_CKPT = FIXTURES / "parity_T" / "vmatcher_T_random.ckpt"


@pytest.fixture(scope="module")
def matcher():
    return vmatcher_hloc.load_model("T", weights=T_CKPT, precision="fp32", device="cpu", thr=0.0)


@pytest.fixture()
def image_files(tmp_path):
    from skimage.data import astronaut

    img = cv2.resize(astronaut(), (160, 120))
    p0, p1 = tmp_path / "a b.png", tmp_path / "sub" / "b.jpg"
    p1.parent.mkdir()
    cv2.imwrite(str(p0), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(p1), cv2.cvtColor(np.ascontiguousarray(img[:, ::-1]), cv2.COLOR_RGB2BGR))
    return p0, p1


def test_random_weights_only_when_asked_by_name(caplog) -> None:
    with caplog.at_level("WARNING"):
        m = vmatcher_hloc.load_model("B", weights="random", precision="fp32", device="cpu")
    assert m.weights == "random" and m.variant == "B" and "random weights" in caplog.text
    with pytest.raises(ValueError, match="weights must be one of official, shipped, random"):
        vmatcher_hloc.load_model("T", weights=None)


def test_shipped_weights_for_a_variant_without_a_file_is_one_line_naming_those_that_have_one(capsys) -> None:
    with pytest.raises(CheckpointError, match=r"no shipped weights for VMatcher-B \(shipped: T\)"):
        vmatcher_hloc.load_model("B", weights="shipped")
    code = cli.main(["match-pair", "a.png", "b.png", "--variant", "B", "--weights", "shipped"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "shipped: T" in err


def test_load_model_defaults_to_the_official_weights(monkeypatch, tmp_path) -> None:
    """The default is the paper's weights; offline without a cached file that is a one-line error naming the
    cache path and the shipped alternative (nothing falls back silently)."""
    from vmatcher_hloc import weights

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv(weights.GDRIVE_URL_ENV, "http://127.0.0.1:9")  # nothing listens: refused at once
    with pytest.raises(weights.WeightsDownloadError) as err:
        vmatcher_hloc.load_model(device="cpu")
    message = str(err.value)
    assert len(message.splitlines()) == 1
    assert str(weights.official_path("B")) in message and "weights='shipped'" in message


def test_variant_names() -> None:
    assert vmatcher_hloc.load_model("vmatcher-t", weights=T_CKPT, device="cpu").variant == "T"
    with pytest.raises(ValueError, match="unknown VMatcher variant 'Q'"):
        vmatcher_hloc.load_model("Q", weights="random")


def test_match_paths_and_arrays_agree(matcher, image_files) -> None:
    p0, p1 = image_files
    from_paths = matcher.match(p0, p1)
    gray0 = cv2.imread(str(p0), cv2.IMREAD_GRAYSCALE)
    gray1 = cv2.imread(str(p1), cv2.IMREAD_GRAYSCALE)
    from_arrays = matcher.match(gray0[..., None], gray1.astype(np.float32) / 255.0)
    rgb0 = cv2.cvtColor(cv2.imread(str(p0)), cv2.COLOR_BGR2RGB)
    assert np.abs(load_gray255(rgb0) - gray0).max() <= 1 + 1e-6  # RGB arrays -> same gray
    assert len(from_paths["scores"]) > 0
    np.testing.assert_allclose(from_paths["keypoints0"], from_arrays["keypoints0"], atol=1e-4)
    np.testing.assert_allclose(from_paths["keypoints1"], from_arrays["keypoints1"], atol=1e-4)
    assert from_paths["keypoints0"].dtype == np.float32 and from_paths["keypoints0"].shape[1] == 2
    assert from_paths["sizes"] == [(160, 120), (160, 120)]


def test_keypoints_are_in_original_pixels(matcher, monkeypatch) -> None:
    """A 100x70 image is processed at 96x64; a keypoint at processed (x, y) maps to (x+.5)*s-.5."""
    def fake(image0, image1):
        assert image0.shape[-2:] == (64, 96)
        k = torch.tensor([[0.0, 0.0], [95.0, 63.0], [47.5, 31.5]])
        return {"keypoints0": k, "keypoints1": k, "scores": torch.ones(3)}

    monkeypatch.setattr(matcher, "match_tensors", fake)
    out = matcher.match(np.zeros((70, 100), np.uint8), np.zeros((70, 100), np.uint8))
    sx, sy = 100 / 96, 70 / 64
    expected = np.array([[0.5 * sx - 0.5, 0.5 * sy - 0.5], [95.5 * sx - 0.5, 63.5 * sy - 0.5],
                         [48 * sx - 0.5, 32 * sy - 0.5]], np.float32)
    np.testing.assert_allclose(out["keypoints0"], expected, atol=1e-5)
    # the centre of the image stays the centre
    np.testing.assert_allclose(out["keypoints0"][2], [(100 - 1) / 2, (70 - 1) / 2], atol=1e-4)


def test_resize_max_and_multiple_of_8() -> None:
    prep = load_and_preprocess(np.zeros((500, 741), np.float32), resize_max=320)
    assert prep.tensor.shape[-2:] == (216, 320)
    np.testing.assert_allclose(prep.scale, [741 / 320, 500 / 216])
    np.testing.assert_allclose(to_original(np.array([[319.5, 215.5]]), prep.scale), [[740.5, 499.5]], atol=1e-4)


def test_resize_force_enlarges_and_maps_back() -> None:
    """hloc's resize_force: the long side becomes resize_max even when that enlarges; a feature of the
    enlarged image maps back onto the same feature of the original (centre-origin convention)."""
    image = np.zeros((100, 150), np.float32)
    image[40:60, 70:90] = 1.0  # a bright square, centre (79.5, 49.5)
    assert load_and_preprocess(image, resize_max=300).tensor.shape[-2:] == (96, 144)  # no enlarging without force
    prep = load_and_preprocess(image, resize_max=300, resize_force=True)
    assert prep.tensor.shape[-2:] == (200, 296)
    big = prep.tensor[0].numpy()
    assert big.min() >= 0.0 and big.max() <= 1.0 + 1e-6  # cubic overshoot clipped
    ys, xs = np.mgrid[:200, :296]
    centroid = [(xs * big).sum() / big.sum(), (ys * big).sum() / big.sum()]
    np.testing.assert_allclose(to_original(np.array([centroid]), prep.scale)[0], [79.5, 49.5], atol=0.02)
    with pytest.raises(ImageError, match="resize_force needs resize_max"):
        load_and_preprocess(image, resize_force=True, name="a.png")


def test_match_reports_processed_sizes(matcher, monkeypatch) -> None:
    seen = []

    def fake(t0, t1):
        seen.append(tuple(t0.shape[-2:]))
        return {"keypoints0": torch.zeros(0, 2), "keypoints1": torch.zeros(0, 2), "scores": torch.zeros(0)}

    monkeypatch.setattr(matcher, "match_tensors", fake)
    out = matcher.match(np.zeros((70, 100), np.uint8), np.zeros((70, 100), np.uint8), 200, resize_force=True)
    assert seen == [(136, 200)] and out["processed_sizes"] == [(200, 136), (200, 136)]
    assert out["sizes"] == [(100, 70), (100, 70)]
    with pytest.raises(ValueError, match="needs resize_max"):
        matcher.match(np.zeros((70, 100), np.uint8), np.zeros((70, 100), np.uint8), resize_force=True)


def test_bad_images(tmp_path, matcher) -> None:
    with pytest.raises(ImageError, match="not found: .*missing.png"):
        matcher.match(tmp_path / "missing.png", tmp_path / "missing.png")
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"not a jpeg at all")
    with pytest.raises(ImageError, match="cannot read image .*corrupt.jpg"):
        load_gray255(corrupt)
    with pytest.raises(ImageError, match="at least 32 px"):
        matcher.match(np.zeros((20, 100), np.uint8), np.zeros((64, 64), np.uint8))
    with pytest.raises(ImageError, match="expected a HxW or HxWx3 image"):
        matcher.match(np.zeros((2, 64, 64, 3), np.uint8), np.zeros((64, 64), np.uint8))
    with pytest.raises(ImageError, match="expected an image array"):
        matcher.match(np.array([object()]), np.zeros((64, 64), np.uint8))
    with pytest.raises(ImageError, match=r"float images must be in \[0, 1\]"):
        matcher.match(np.full((64, 64), 200.0), np.zeros((64, 64), np.uint8))


def test_wrong_variant_checkpoint() -> None:
    with pytest.raises(CheckpointError) as err:
        vmatcher_hloc.load_model("B", weights=T_CKPT, precision="fp32", device="cpu")
    message = str(err.value)
    assert "vmatcher_T_random.ckpt" in message and "vmatcher-t" in message and "missing" in message


def test_load_model_from_checkpoint_detects_variant() -> None:
    m = vmatcher_hloc.load_model_from_checkpoint(T_CKPT, precision="fp32", device="cpu")
    assert m.variant == "T" and len(m.net.vim_layers) == 14


def test_precision_resolution() -> None:
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu) == "fp32"
    assert resolve_precision("auto", cpu) in ("bf16", "fp32")
    assert resolve_precision("auto", torch.device("cuda")) == "fp16"
    with pytest.raises(ValueError, match="needs a CUDA device"):
        resolve_precision("fp16", cpu)
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("int8", cpu)


@pytest.mark.parametrize("avx512_bf16, amx, expected", [(False, False, "fp32"), (True, False, "bf16"),
                                                        (False, True, "bf16")])
def test_auto_precision_needs_native_bf16(monkeypatch, avx512_bf16, amx, expected) -> None:
    """oneDNN emulates bf16 on plain AVX-512 (its own support check says yes there): auto must pick fp32."""
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    assert resolve_precision("auto", torch.device("cpu")) == expected


def test_explicit_bf16_on_emulating_cpu_warns(monkeypatch, caplog) -> None:
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    with caplog.at_level("WARNING"):
        assert resolve_precision("bf16", torch.device("cpu")) == "bf16"
    assert "no native bf16" in caplog.text


def test_cli_match_pair(image_files, tmp_path, capsys) -> None:
    p0, p1 = image_files
    out_png, out_json = tmp_path / "m.png", tmp_path / "m.json"
    code = cli.main(["match-pair", str(p0), str(p1), "--weights", str(T_CKPT), "--precision", "fp32",
                     "--out", str(out_png), "--json", str(out_json)])
    assert code == 0
    printed = capsys.readouterr().out
    data = json.loads(out_json.read_text())
    assert f"{len(data['scores'])} matches in" in printed
    assert len(data["keypoints0"]) == len(data["scores"])
    picture = cv2.imread(str(out_png))
    assert picture.shape == (120, 320, 3)


def test_cli_errors_are_one_line(tmp_path, capsys) -> None:
    code = cli.main(["match-pair", str(tmp_path / "nope.png"), str(tmp_path / "nope.png"),
                     "--weights", str(T_CKPT), "--precision", "fp32"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "nope.png" in err and len(err.splitlines()) == 1
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"garbage")
    code = cli.main(["match-pair", str(tmp_path / "x.png"), str(tmp_path / "x.png"), "--weights", str(bad)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "bad.ckpt" in err and len(err.splitlines()) == 1


def test_model_calls_leave_the_callers_tf32_flags_alone(monkeypatch) -> None:
    """Exact fp32 on CUDA turns TF32 off only inside the model's calls (faked CUDA device), and loading a
    model never touches the flags."""
    from vmatcher_hloc.api import exact_fp32_matmuls

    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", True)
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", True)
    vmatcher_hloc.load_model("T", weights=T_CKPT, device="cpu", precision="fp32")
    assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
    with exact_fp32_matmuls(torch.device("cuda"), "fp32"):
        assert not torch.backends.cuda.matmul.allow_tf32 and not torch.backends.cudnn.allow_tf32
    assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
    with exact_fp32_matmuls(torch.device("cuda"), "fp16"):
        assert torch.backends.cuda.matmul.allow_tf32


def test_scores_are_confidences_in_both_modes(image_files) -> None:
    """``scores`` mean one thing: a confidence in [0, 1]; Opt mode's logits come under their own name."""
    p0, p1 = image_files
    full = vmatcher_hloc.load_model("T", weights=T_CKPT, device="cpu", precision="fp32", thr=0.0).match(p0, p1)
    opt = vmatcher_hloc.load_model("T", weights=T_CKPT, device="cpu", precision="fp32", opt=True,
                                   thr=-1e9).match(p0, p1)
    for out in (full, opt):
        assert len(out["scores"]) > 0 and out["scores"].min() >= 0 and out["scores"].max() <= 1
    assert "logits" in opt and "logits" not in full
    order = np.argsort(opt["logits"])
    assert np.all(np.diff(opt["scores"][order]) >= 0)  # a monotone map of the logits
    np.testing.assert_allclose(opt["scores"], 1 / (1 + np.exp(-(opt["logits"] + 1e9))), rtol=1e-6)


def test_disparity_errors() -> None:
    disparity = np.full((10, 20), 3.0, np.float32)
    disparity[:, 15:] = np.inf
    k0 = np.array([[10.0, 5.0], [12.0, 2.0], [16.0, 5.0]])
    k1 = np.array([[7.0, 5.0], [7.0, 2.0], [13.0, 5.0]])
    err = disparity_errors(k0, k1, disparity)
    np.testing.assert_allclose(err[:2], [0.0, 2.0])
    assert np.isnan(err[2])  # invalid GT disparity


def test_backbone_cache_gives_the_same_matches_and_stays_bounded() -> None:
    """Matching pairs that share images with ``backbone_cache_mb``: the same keypoints and scores as without
    (bit for bit), one backbone run per distinct image, and never more cached than the bound."""
    from vmatcher_hloc import load_model

    g = torch.Generator().manual_seed(0)
    base = torch.rand(1, 1, 96, 128, generator=g)
    images = [base, base.roll(3, -1), base.roll(-5, -2), base.flip(-1)]
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    plain = load_model("T", weights=T_CKPT, device="cpu", precision="fp32", thr=0.0)
    cached = load_model("T", weights=T_CKPT, device="cpu", precision="fp32", thr=0.0, backbone_cache_mb=64)
    assert plain.backbone_cache is None
    for i, j in pairs:
        ref, got = (m.match_tensors(images[i], images[j]) for m in (plain, cached))
        assert len(ref["scores"]) > 20
        for key in ("keypoints0", "keypoints1", "scores"):
            assert torch.equal(ref[key], got[key]), (i, j, key)
    cache = cached.backbone_cache
    assert (cache.misses, cache.hits) == (4, 2 * len(pairs) - 4)
    per_image = cache.bytes // 4
    small = load_model("T", weights=T_CKPT, device="cpu", precision="fp32", thr=0.0,
                       backbone_cache_mb=2.5 * per_image / 2 ** 20)  # room for two images
    for i, j in pairs:
        small.match_tensors(images[i], images[j])
        assert small.backbone_cache.bytes <= small.backbone_cache.max_bytes and len(small.backbone_cache.entries) <= 2

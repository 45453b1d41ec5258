"""Ground truth for training: homography and depth cases map known points to where they must go."""

import math

import numpy as np
import pytest
import torch

from vmatcher_hloc.train.geometry import warp_depth, warp_homography
from vmatcher_hloc.train.supervision import (SupervisionError, cell_points, coarse_supervision, fine_offsets,
                                             fine_supervision)


def _batch(H, size=64):
    return {"image0": torch.zeros(1, 1, size, size), "image1": torch.zeros(1, 1, size, size),
            "H_0to1": torch.as_tensor(H, dtype=torch.float32)[None]}


def _reconstruct(spv, f, grid_w):
    """Image-1 point implied by the ground truth: 8 * cell_j + offset(j_f) + residual."""
    m = f["f_m_ids"]
    p0 = cell_points(spv_i(spv, m), grid_w) + fine_offsets()[f["f_i_ids"]]
    p1 = cell_points(spv_j(spv, m), grid_w) + fine_offsets()[f["f_j_ids"]] + f["expec_f_gt"]
    return p0, p1


def spv_i(ids, m):
    return ids["i_ids"][m]


def spv_j(ids, m):
    return ids["j_ids"][m]


def test_fine_offsets_are_the_reference_grid():
    off = fine_offsets()
    assert off.shape == (64, 2)
    assert off[0].tolist() == [-3.5, -3.5] and off[7].tolist() == [3.5, -3.5] and off[63].tolist() == [3.5, 3.5]


def test_translation_coarse_and_fine_ground_truth():
    t = (11.3, 5.8)  # -> one cell right, one cell down (rounded), residual (0.3, -0.2) at pixel level
    spv = coarse_supervision(_batch([[1, 0, t[0]], [0, 1, t[1]], [0, 0, 1]]), (8, 8), (8, 8))
    i, j = spv["spv_i_ids"], spv["spv_j_ids"]
    assert len(i) > 30
    assert torch.equal(j % 8, i % 8 + 1) and torch.equal(j // 8, i // 8 + 1)
    assert not (i == 0).any()  # the reference ignores cell 0
    # overlap weight: (1 - 2 * 0.4125) * (1 - 2 * 0.275)
    assert torch.allclose(spv["spv_weight"], torch.tensor((1 - 2 * abs(11.3 / 8 - 1)) * (1 - 2 * abs(5.8 / 8 - 1))))
    ids = {"i_ids": i, "j_ids": j}
    f = fine_supervision(_batch([[1, 0, t[0]], [0, 1, t[1]], [0, 0, 1]]), spv["spv_b_ids"], i, j, (8, 8), (8, 8))
    assert len(f["f_m_ids"]) > 0
    assert torch.allclose(f["expec_f_gt"], torch.tensor([0.3, -0.2]).expand_as(f["expec_f_gt"]), atol=1e-5)
    p0, p1 = _reconstruct(ids, f, 8)
    assert torch.allclose(p1, p0 + torch.tensor(t), atol=1e-5)
    assert torch.equal(f["f_j_di"] * 8 + f["f_j_dj"], f["f_j_ids"])


def test_rotation_homography_ground_truth_is_exact():
    a = math.radians(20)
    c, s = math.cos(a), math.sin(a)
    H = np.array([[1.1 * c, -1.1 * s, 20], [1.1 * s, 1.1 * c, -10], [1e-4, -2e-4, 1]])
    batch = _batch(H, 96)
    spv = coarse_supervision(batch, (12, 12), (12, 12))
    assert len(spv["spv_i_ids"]) > 20
    # every coarse GT pair is mutual: the warped cell point rounds to cell j
    p0 = cell_points(spv["spv_i_ids"], 12)
    valid, w = warp_homography(p0[None], torch.tensor(H, dtype=torch.float32)[None], (96, 96))
    assert torch.equal((w[0] / 8).round().long()[:, 0] + (w[0] / 8).round().long()[:, 1] * 12, spv["spv_j_ids"])
    f = fine_supervision(batch, spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"], (12, 12), (12, 12))
    p0, p1 = _reconstruct({"i_ids": spv["spv_i_ids"], "j_ids": spv["spv_j_ids"]}, f, 12)
    _, expected = warp_homography(p0[None], torch.tensor(H, dtype=torch.float32)[None], (96, 96))
    assert torch.allclose(p1, expected[0], atol=1e-4)
    assert f["expec_f_gt"].abs().max() <= 0.5 + 1e-6


def test_validity_masks_remove_matches():
    H = [[1, 0, 8], [0, 1, 0], [0, 0, 1]]
    batch = _batch(H)
    full = coarse_supervision(batch, (8, 8), (8, 8))
    batch["valid0"] = torch.ones(1, 64, 64, dtype=torch.bool)
    batch["valid0"][:, :, 32:] = False  # right half of image 0 has no content
    half = coarse_supervision(batch, (8, 8), (8, 8))
    assert 0 < len(half["spv_i_ids"]) < len(full["spv_i_ids"])
    assert ((half["spv_i_ids"] % 8) * 8 < 32).all()


def _plane_depth_batch(tx=0.1, z=2.0, size=64, f=50.0):
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])
    T = torch.eye(4)
    T[0, 3] = -tx  # camera 1 is moved by +tx along x: points move left by f * tx / z
    depth = torch.full((1, size, size), z)
    return {"image0": torch.zeros(1, 1, size, size), "image1": torch.zeros(1, 1, size, size),
            "depth0": depth, "depth1": depth.clone(), "K0": K[None], "K1": K[None], "T_0to1": T[None],
            "T_1to0": torch.linalg.inv(T)[None]}


def test_depth_warp_of_a_fronto_parallel_plane():
    batch = _plane_depth_batch()
    shift = -50.0 * 0.1 / 2.0  # -2.5 px
    pts = torch.tensor([[[10.0, 12.0], [30.5, 40.25]]])
    valid, w = warp_depth(pts, batch["depth0"], batch["depth1"], batch["T_0to1"], batch["K0"], batch["K1"])
    assert valid.all()
    assert torch.allclose(w, pts + torch.tensor([shift, 0.0]), atol=5e-3)  # +1e-4 in the divisor (reference)
    spv = coarse_supervision(batch, (8, 8), (8, 8))
    assert torch.equal(spv["spv_j_ids"], spv["spv_i_ids"])  # -2.5 px rounds to the same cell
    f = fine_supervision(batch, spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"], (8, 8), (8, 8))
    p0, p1 = _reconstruct({"i_ids": spv["spv_i_ids"], "j_ids": spv["spv_j_ids"]}, f, 8)
    assert len(p0) > 100 and torch.allclose(p1, p0 + torch.tensor([shift, 0.0]), atol=5e-3)


def test_depth_consistency_check_rejects_occluded_points():
    batch = _plane_depth_batch()
    spv = coarse_supervision(batch, (8, 8), (8, 8))
    assert len(fine_supervision(batch, spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"], (8, 8),
                                (8, 8))["f_m_ids"]) > 100
    batch["depth1"] = batch["depth1"] * 0.5  # image 1 sees something much closer: inconsistent
    f = fine_supervision(batch, spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"], (8, 8), (8, 8))
    assert len(f["f_m_ids"]) == 0
    batch["depth0"][:] = 0  # no depth: nothing to supervise
    assert len(coarse_supervision(batch, (8, 8), (8, 8))["spv_i_ids"]) == 0


def test_missing_geometry_is_a_clear_error():
    with pytest.raises(SupervisionError, match="H_0to1"):
        coarse_supervision({"image0": torch.zeros(1, 1, 32, 32), "image1": torch.zeros(1, 1, 32, 32)}, (4, 4), (4, 4))

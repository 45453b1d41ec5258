"""Ground truth for the coarse and the two fine stages, in the conventions of the reference (ELoFTR).

The reference's conventions, replicated on purpose so that weights trained here stay interchangeable
with the official ones:
- coarse point of cell c = 8 * (col, row) (the cell's top-left pixel index), times ``scale``;
- fine point of pixel q (0..63, row-major) in the 8x8 window of cell c = 8 * cell + (q % 8, q // 8) - 3.5;
- these numbers are warped *as they are* by the ground-truth geometry;
- stage-2 ground truth is the sub-pixel residual in [-0.5, 0.5] of the nearest fine pixel; the loss
  gathers its 3x3 window with the inference-time indexing quirk (see ``losses.stage2_expectation``).

A batch is a dict with ``image0``/``image1`` (N, 1, H, W) and either ``H_0to1`` (N, 3, 3) (+ optional
``valid0``/``valid1`` (N, H, W) content masks) or ``depth0``/``depth1`` (N, H, W), ``K0``/``K1``
(N, 3, 3), ``T_0to1``/``T_1to0`` (N, 4, 4); optional ``scale0``/``scale1`` (N, 2) map input pixels to
the pixels of the geometry (original image), and ``mask0``/``mask1`` (N, h_c, w_c) mark padding.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch

from ..errors import VMatcherError
from .geometry import warp_depth, warp_homography

Warp = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]

WINDOW = 8
STRIDE = 8


class SupervisionError(VMatcherError):
    """A training batch lacks the geometry needed to compute ground truth."""


def _no_autocast(fn):
    """Ground truth is geometry: always fp32, whatever autocast the training step runs under."""
    @functools.wraps(fn)
    def wrapper(batch, *args, **kwargs):
        with torch.autocast(batch["image0"].device.type, enabled=False):
            return fn(batch, *args, **kwargs)
    return wrapper


def fine_offsets(window: int = WINDOW, device: torch.device | None = None) -> torch.Tensor:
    """(window*window, 2) offsets (x, y) of the window pixels: (k % W, k // W) - W // 2 + 0.5."""
    k = torch.arange(window * window, device=device)
    return torch.stack([k % window, k // window], dim=-1).float() - window // 2 + 0.5


def cell_points(ids: torch.Tensor, grid_w: int, stride: int = STRIDE) -> torch.Tensor:
    """Cell index -> (x, y) = stride * (col, row), float."""
    return torch.stack([ids % grid_w, torch.div(ids, grid_w, rounding_mode="floor")], dim=-1).float() * stride


def _scale(batch: dict, key: str, n: int, device: torch.device) -> torch.Tensor:
    s = batch.get(key)
    if s is None:
        return torch.ones(n, 2, device=device)
    return s.to(device=device, dtype=torch.float32).reshape(n, 2)


def make_warp(batch: dict, direction: str, check_depth: bool = True) -> Warp:
    """Return ``warp(pts (n, L, 2), b_idx (n,)) -> (valid (n, L), warped (n, L, 2))`` for 0->1 or 1->0.

    Points are in the geometry's pixels (input pixels times ``scale``). ``check_depth=False`` skips the
    depth-consistency test (the reference's coarse level), keeping the non-zero-depth and bounds tests.
    """
    a, b = ("0", "1") if direction == "0to1" else ("1", "0")
    if "H_0to1" in batch:
        H = batch["H_0to1"].float()
        if direction != "0to1":
            H = torch.linalg.inv(H)
        hw = batch[f"image{b}"].shape[-2:]
        sb = _scale(batch, f"scale{b}", H.shape[0], H.device)
        va, vb = batch.get(f"valid{a}"), batch.get(f"valid{b}")

        def warp(pts: torch.Tensor, idx: torch.Tensor):
            # bounds are checked in the geometry's pixels: image size times scale
            hw_geo = (hw[0] * float(sb[idx, 1].max()), hw[1] * float(sb[idx, 0].max()))
            return warp_homography(pts, H[idx], hw_geo, None if va is None else va[idx],
                                   None if vb is None else vb[idx])
        return warp
    if "depth0" in batch:
        keys = [f"depth{a}", f"depth{b}", f"T_{a}to{b}", f"K{a}", f"K{b}"]
        missing = [k for k in keys if k not in batch]
        if missing:
            raise SupervisionError(f"depth supervision needs {', '.join(missing)} in the batch")
        da, db, T, Ka, Kb = (batch[k].float() for k in keys)

        def warp(pts: torch.Tensor, idx: torch.Tensor):
            return warp_depth(pts, da[idx], db[idx], T[idx], Ka[idx], Kb[idx],
                              consistency_thr=0.2 if check_depth else float("inf"))
        return warp
    raise SupervisionError("a training batch needs 'H_0to1' (homography) or 'depth0'/'depth1' (depth) "
                           f"for ground truth; it has {', '.join(sorted(batch))}")


@_no_autocast
@torch.no_grad()
def coarse_supervision(batch: dict, hw0_c: tuple[int, int], hw1_c: tuple[int, int],
                       stride: int = STRIDE) -> dict[str, torch.Tensor]:
    """Mutual-nearest ground-truth coarse matches (reference ``spvs_coarse``).

    Returns ``spv_b_ids``, ``spv_i_ids``, ``spv_j_ids`` (K,) and ``spv_weight`` (K,) = overlap area of the
    warped cell with its nearest cell, in [0, 1]. Cell 0 of image 0 is never a match (reference).
    """
    image0 = batch["image0"]
    n, device = image0.shape[0], image0.device
    (h0, w0), (h1, w1) = hw0_c, hw1_c
    s0, s1 = _scale(batch, "scale0", n, device), _scale(batch, "scale1", n, device)
    idx = torch.arange(n, device=device)
    pts0 = cell_points(torch.arange(h0 * w0, device=device), w0, stride)[None] * s0[:, None]
    pts1 = cell_points(torch.arange(h1 * w1, device=device), w1, stride)[None] * s1[:, None]
    valid01, w01 = make_warp(batch, "0to1", check_depth=False)(pts0, idx)
    valid10, w10 = make_warp(batch, "1to0", check_depth=False)(pts1, idx)
    if "mask0" in batch:
        valid01 &= batch["mask0"].reshape(n, -1).bool()
        valid10 &= batch["mask1"].reshape(n, -1).bool()
    w01_c = w01 / (stride * s1[:, None])
    w10_c = w10 / (stride * s0[:, None])
    r01, r10 = w01_c.round(), w10_c.round()
    overlap = (1.0 - 2 * (w01_c - r01).abs()).prod(-1)

    def nearest(r: torch.Tensor, valid: torch.Tensor, h: int, w: int) -> torch.Tensor:
        r = r.long()
        ok = valid & (r[..., 0] >= 0) & (r[..., 0] < w) & (r[..., 1] >= 0) & (r[..., 1] < h)
        return torch.where(ok, r[..., 0] + r[..., 1] * w, torch.full_like(r[..., 0], -1))

    nn01 = nearest(r01, valid01, h1, w1)
    nn10 = nearest(r10, valid10, h0, w0)
    loop = torch.gather(nn10, 1, nn01.clamp(min=0))
    correct = (nn01 >= 0) & (loop == torch.arange(h0 * w0, device=device)[None])
    correct[:, 0] = False  # ignore the top-left corner (reference)
    b_ids, i_ids = torch.where(correct)
    j_ids = nn01[b_ids, i_ids]
    return {"spv_b_ids": b_ids, "spv_i_ids": i_ids, "spv_j_ids": j_ids,
            "spv_weight": overlap[b_ids, i_ids].clamp(min=0)}


@_no_autocast
@torch.no_grad()
def fine_supervision(batch: dict, b_ids: torch.Tensor, i_ids: torch.Tensor, j_ids: torch.Tensor,
                     hw0_c: tuple[int, int], hw1_c: tuple[int, int], window: int = WINDOW,
                     stride: int = STRIDE) -> dict[str, torch.Tensor]:
    """Pixel-level and sub-pixel ground truth for the windows of the given coarse pairs (``spvs_fine``).

    For each of the M pairs, every pixel of image 0's 8x8 window is warped into image 1 and snapped to the
    nearest pixel of the 8x8 centre of image 1's window. Returns:
    ``f_m_ids``, ``f_i_ids`` (P,) window index and image-0 pixel (0..63); ``f_j_ids`` (P,) image-1 pixel in
    the central 8x8 (0..63), ``f_j_di``/``f_j_dj`` its row/column; ``f_weight`` (P,) overlap in [0, 1];
    ``expec_f_gt`` (P, 2) the residual (x, y) in [-0.5, 0.5] pixels.
    """
    device = batch["image0"].device
    n = batch["image0"].shape[0]
    m = len(b_ids)
    s0, s1 = _scale(batch, "scale0", n, device)[b_ids], _scale(batch, "scale1", n, device)[b_ids]
    offsets = fine_offsets(window, device)
    pts0 = (cell_points(i_ids, hw0_c[1], stride)[:, None] + offsets[None]) * s0[:, None]  # (M, WW, 2)
    pt1 = cell_points(j_ids, hw1_c[1], stride) * s1  # (M, 2)
    warp = make_warp(batch, "0to1", check_depth=True)
    valid = torch.zeros(m, window * window, dtype=torch.bool, device=device)
    warped = torch.zeros(m, window * window, 2, device=device)
    for b in torch.unique(b_ids).tolist():
        sel = b_ids == b
        v, w = warp(pts0[sel].reshape(1, -1, 2), torch.tensor([b], device=device))
        valid[sel], warped[sel] = v.reshape(-1, window * window), w.reshape(-1, window * window, 2)
    delta = (warped - pt1[:, None]) / s1[:, None] + window // 2 - 0.5
    rounded = delta.round()
    weight = (1.0 - 2 * (delta - rounded).abs()).prod(-1)
    r = rounded.long()
    inb = (r[..., 0] >= 0) & (r[..., 0] < window) & (r[..., 1] >= 0) & (r[..., 1] < window)
    ok = valid & inb
    f_m, f_i = torch.where(ok)
    f_j = r[f_m, f_i, 0] + r[f_m, f_i, 1] * window
    return {"f_m_ids": f_m, "f_i_ids": f_i, "f_j_ids": f_j,
            "f_j_di": torch.div(f_j, window, rounding_mode="floor"), "f_j_dj": f_j % window,
            "f_weight": weight[f_m, f_i].clamp(min=0), "expec_f_gt": (delta - rounded)[f_m, f_i]}

"""Point warping for supervision: by homography (with validity masks) or by depth + intrinsics + pose.

Coordinates are (x, y) in the reference's keypoint convention (coarse points at 8 x cell index, fine points
relative to them; see :mod:`.supervision`): the same numbers the matcher outputs, warped as they are. This
keeps trained weights interchangeable with the official ones.
"""

from __future__ import annotations

import torch


def _sample_nearest(maps: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Nearest-pixel lookup of (N, H, W) maps at (N, L, 2) points (rounded, clamped to the image)."""
    n, h, w = maps.shape
    idx = pts.round().long()
    x = idx[..., 0].clamp(0, w - 1)
    y = idx[..., 1].clamp(0, h - 1)
    return maps.reshape(n, -1).gather(1, y * w + x)


def inside(pts: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """(N, L) bool: strictly inside (0, w-1) x (0, h-1), the covisibility test of the reference."""
    h, w = hw
    return (pts[..., 0] > 0) & (pts[..., 0] < w - 1) & (pts[..., 1] > 0) & (pts[..., 1] < h - 1)


@torch.no_grad()
def warp_homography(pts0: torch.Tensor, H_0to1: torch.Tensor, hw1: tuple[int, int],
                    valid0: torch.Tensor | None = None,
                    valid1: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp (N, L, 2) points by (N, 3, 3) homographies.

    Returns (valid (N, L) bool, warped (N, L, 2)). A point is valid when it lands inside image 1 and,
    if given, the (N, H, W) validity masks (image content present, e.g. not warped-in black) hold at
    the point in image 0 and at its warped position in image 1.
    """
    H = H_0to1.to(pts0.dtype)
    ph = torch.cat([pts0, torch.ones_like(pts0[..., :1])], dim=-1) @ H.transpose(1, 2)
    z = ph[..., 2:]
    warped = ph[..., :2] / torch.where(z.abs() < 1e-8, torch.full_like(z, 1e-8), z)
    valid = inside(warped, hw1) & (z[..., 0] > 0)
    if valid0 is not None:
        valid &= _sample_nearest(valid0.float(), pts0) > 0.5
    if valid1 is not None:
        valid &= _sample_nearest(valid1.float(), warped) > 0.5
    return valid, warped


@torch.no_grad()
def warp_depth(pts0: torch.Tensor, depth0: torch.Tensor, depth1: torch.Tensor, T_0to1: torch.Tensor,
               K0: torch.Tensor, K1: torch.Tensor,
               consistency_thr: float = 0.2) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp (N, L, 2) points of image 0 into image 1 with depth, intrinsics and relative pose.

    As the reference ``warp_kpts``: depth looked up at the rounded point, unproject, transform, project;
    valid = depth0 > 0, inside image 1, and |d1 - d_computed| / d1 < ``consistency_thr``. Depth lookups
    clamp to the image (the reference wraps negative indices for points at -3.5 px).
    """
    d0 = _sample_nearest(depth0, pts0)
    nonzero = d0 > 0
    ph = torch.cat([pts0, torch.ones_like(pts0[..., :1])], dim=-1) * d0[..., None]
    cam0 = torch.linalg.inv(K0.to(pts0.dtype)) @ ph.transpose(1, 2)
    cam1 = T_0to1[:, :3, :3].to(pts0.dtype) @ cam0 + T_0to1[:, :3, 3:].to(pts0.dtype)
    z_computed = cam1[:, 2, :]
    proj = (K1.to(pts0.dtype) @ cam1).transpose(1, 2)
    warped = proj[..., :2] / (proj[..., 2:] + 1e-4)
    covisible = inside(warped, depth1.shape[1:3])
    d1 = _sample_nearest(depth1, torch.where(covisible[..., None], warped.floor(), torch.zeros_like(warped)))
    consistent = ((d1 - z_computed) / d1.clamp(min=1e-8)).abs() < consistency_thr
    valid = nonzero & covisible & consistent & (d1 > 0)
    return valid, warped

"""Nearest keypoint within a radius on a uniform grid (numba). Importing this module requires numba.

``grid_nn`` answers what it can answer *for certain* and flags the rest, so that the caller can ask scipy's KD-tree
(hloc's reference) for those: status 0 = no keypoint within ``max_error``, 1 = unique nearest keypoint ``ids[i]``
within ``max_error``, 2 = uncertain (equidistant nearest keypoints, whose choice depends on the KD-tree traversal,
or a distance within rounding of ``max_error``).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def grid_nn(q, pts, order, cstart, ox, oy, nx, ny, cell, max_error):
    """``q`` (n, 2) float64 queries; keypoints ``pts`` bucketed in a dense ``nx`` x ``ny`` grid of ``cell`` px
    (cell >= max_error) whose cell (x, y) holds ``order[cstart[x * ny + y]:cstart[x * ny + y + 1]]``."""
    n = q.shape[0]
    ids = np.full(n, -1, np.int64)
    status = np.zeros(n, np.int8)
    tol = 1e-9 * max(1.0, max_error)
    for i in range(n):
        qx, qy = q[i, 0], q[i, 1]
        cx = np.int64(np.floor(qx / cell)) - ox
        cy = np.int64(np.floor(qy / cell)) - oy
        best = np.inf
        second = np.inf
        best_id = -1
        for x in range(cx - 1, cx + 2):
            if x < 0 or x >= nx:
                continue
            for y in range(cy - 1, cy + 2):
                if y < 0 or y >= ny:
                    continue
                c = x * ny + y
                for k in range(cstart[c], cstart[c + 1]):
                    p = order[k]
                    ex = qx - pts[p, 0]
                    ey = qy - pts[p, 1]
                    d2 = ex * ex + ey * ey
                    if d2 < best:
                        second = best
                        best = d2
                        best_id = p
                    elif d2 < second:
                        second = d2
        if best_id < 0:
            continue
        dist = np.sqrt(best)
        if dist > max_error + tol:
            continue  # nothing within max_error (keypoints outside the 3 x 3 cells are farther than a cell)
        if abs(dist - max_error) <= tol or second <= best * (1 + 1e-9) + 1e-18:
            status[i] = 2
            continue
        status[i] = 1
        ids[i] = best_id
    return ids, status

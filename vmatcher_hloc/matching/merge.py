"""Vectorised keypoint quantization, merging and match assignment with hloc's ``match_dense`` semantics.

hloc turns raw dense matches into per-image keypoints with Python loops (a ``Counter`` per cell, tuples as dict
keys). This module computes the same result with numpy, exactly:

* cells (at most one keypoint each) and sub-bins come from ``to_cpts`` in float32, like hloc; a cell's id is the
  order of its first appearance in the image's stream of raw keypoints (seeds first, then pairs in the sorted
  aggregation order, image0 side before image1 side);
* sub-bin weights are summed in float32 in the same order as hloc's ``Counter`` (``np.add.at`` is sequential), so
  sums are bit-identical; the winning sub-bin of a cell is the largest sum, ties to the first-inserted sub-bin
  (``Counter.most_common(1)`` uses ``max``);
* ``score`` dtypes follow hloc's list-to-array promotion (float64 as soon as a winning sum is a Python float, i.e.
  a seed-only bin);
* n-to-1 removal reproduces hloc's ``get_grouped_ids`` order (``np.argsort``) so that score ties resolve alike.
"""

from __future__ import annotations

import logging

from collections import Counter, OrderedDict
from itertools import chain
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial import KDTree

logger = logging.getLogger(__name__)


def to_cpts(kpts: np.ndarray, ps: float) -> np.ndarray:
    """Snap keypoints to the centres of a ``ps``-pixel grid (hloc ``to_cpts``, as an (N, 2) array); ps 0: unchanged."""
    if ps > 0.0:
        kpts = np.round(np.round((kpts + 0.5) / ps) * ps - 0.5, 2)
    return kpts


def coord_keys(cpts: np.ndarray) -> np.ndarray:
    """One uint64 per (x, y) float32 pair, equal iff the coordinates are equal (−0.0 folded onto +0.0)."""
    c = np.ascontiguousarray(cpts, dtype=np.float32) + np.float32(0.0)
    if len(c) == 0:
        return np.zeros(0, np.uint64)
    return c.view(np.uint64).reshape(-1)


def _group_first_argmax(ids: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Per distinct id, the index with the highest score; ties to the first index in ``np.argsort(ids)`` order.

    That is hloc's ``get_grouped_ids`` + ``argmax``; without score ties the order does not matter and a scatter-max
    suffices, with ties the same ``np.argsort`` call as hloc's decides.
    """
    n_ids = int(ids.max()) + 1
    if n_ids <= max(16 * len(ids), 1 << 17):  # dense scatter arrays stay small
        best = np.full(n_ids, -np.inf, dtype=np.result_type(scores.dtype, np.float32))
        np.maximum.at(best, ids, scores)
        cand = np.flatnonzero(scores == best[ids])
        if len(cand) == np.count_nonzero(np.bincount(ids, minlength=n_ids)):  # one winner per group: no ties
            return cand
    order = np.argsort(ids)  # same call as hloc's get_grouped_ids: identical tie order
    sid, ss = ids[order], scores[order]
    starts = np.flatnonzero(np.r_[True, sid[1:] != sid[:-1]])
    gmax = np.maximum.reduceat(ss, starts)
    group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(sid)]))
    cand = np.flatnonzero(ss == gmax[group])
    gc = group[cand]
    first = cand[np.r_[True, gc[1:] != gc[:-1]]]
    return order[first]


def kpids_to_matches0(kpt_ids0: np.ndarray, kpt_ids1: np.ndarray,
                      scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint ids of raw matches -> hloc ``matches0`` (int32) and ``matching_scores0`` (float16), mutual-best only."""
    valid = (kpt_ids0 != -1) & (kpt_ids1 != -1)
    m0 = np.asarray(kpt_ids0[valid], dtype=np.int64)
    m1 = np.asarray(kpt_ids1[valid], dtype=np.int64)
    s = scores[valid]
    if len(m0) == 0:
        return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.float16)
    mark = np.zeros(len(m0), dtype=bool)
    mark[_group_first_argmax(m0, s)] = True
    keep1 = _group_first_argmax(m1, s)
    keep = keep1[mark[keep1]]  # kept by both (hloc: set intersection; order is irrelevant, id0s are unique)
    if len(keep) == 0:
        return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.float16)
    n = int(m0[keep].max()) + 1
    matches0 = np.full(n, -1, dtype=np.int32)
    scores0 = np.zeros(n, dtype=np.float64)
    matches0[m0[keep]] = m1[keep]
    scores0[m0[keep]] = s[keep]
    return matches0, scores0.astype(np.float16)


try:  # optional fast path for nearest-keypoint snapping
    from . import _nn_numba
except Exception:  # numba missing or broken: KD-tree only
    _nn_numba = None


class FixedKeypoints:
    """Keypoints that never change (reference features or a finished image): nearest-neighbour snapping.

    Equal to hloc's ``KDTree(keypoints).query(kpts)`` + ``dist <= max_error``, with the work done once per image
    instead of per pair. With numba, a uniform grid of ``max_error`` cells answers every query whose answer is
    certain; without it, a KD-tree query bounded by ``max_error`` for two neighbours does. Queries with equidistant
    nearest keypoints (their answer depends on the KD-tree's traversal order) or a distance within rounding of
    ``max_error`` are re-run exactly as hloc runs them, so results are identical, ties included.
    """

    def __init__(self, keypoints: np.ndarray):
        self.keypoints = np.asarray(keypoints)
        self._tree = None
        self._grids: dict[float, tuple] = {}

    def __len__(self) -> int:
        return len(self.keypoints)

    def _exact(self, kpts: np.ndarray, max_error: float) -> np.ndarray:
        """hloc's query, verbatim."""
        if self._tree is None:
            self._tree = KDTree(np.array(self.keypoints))
        dist, ids = self._tree.query(kpts)
        ids = np.asarray(ids, dtype=np.int64)
        ids[~(dist <= max_error)] = -1
        return ids

    def _grid(self, max_error: float):
        """Dense bucket grid (CSR) with cells of at least ``max_error`` px, at most ~4 cells per keypoint."""
        grid = self._grids.get(max_error)
        if grid is None:
            pts = np.ascontiguousarray(self.keypoints, dtype=np.float64)
            lo, hi = pts.min(0), pts.max(0)
            extent = np.maximum(hi - lo, 1.0)
            cell = max(float(max_error), float(np.sqrt(extent.prod() / (4 * len(pts) + 1024))))
            c = np.floor(pts / cell).astype(np.int64)
            ox, oy = c.min(0)
            nx, ny = (c.max(0) - c.min(0) + 1)
            flat = (c[:, 0] - ox) * ny + (c[:, 1] - oy)
            order = np.argsort(flat, kind="stable").astype(np.int64)
            cstart = np.zeros(nx * ny + 1, np.int64)
            np.cumsum(np.bincount(flat, minlength=nx * ny), out=cstart[1:])
            grid = self._grids[max_error] = (pts, order, cstart, int(ox), int(oy), int(nx), int(ny), cell)
        return grid

    def assign(self, kpts: np.ndarray, max_error: float) -> np.ndarray:
        """Id of the nearest keypoint within ``max_error`` (hloc ``assign_keypoints(update=False)``), else −1."""
        global _nn_numba
        if len(self.keypoints) == 0 or len(kpts) == 0:
            return np.full(len(kpts), -1, dtype=np.int64)
        q = np.ascontiguousarray(kpts, dtype=np.float64)
        if not (max_error > 0 and np.isfinite(q).all() and np.abs(q).max() < 1e6
                and np.isfinite(self.keypoints).all() and np.abs(self.keypoints).max() < 1e6):
            return self._exact(kpts, max_error)
        if _nn_numba is not None:
            try:
                ids, status = _nn_numba.grid_nn(q, *self._grid(float(max_error)), float(max_error))
            except Exception as err:  # numba failed to compile: KD-tree from now on
                logger.warning("numba nearest-neighbour kernel unavailable (%s); using the KD-tree.", err)
                _nn_numba = None
            else:
                unsure = status == 2
                if unsure.any():
                    ids[unsure] = self._exact(np.asarray(kpts)[unsure], max_error)
                return ids
        if self._tree is None:
            self._tree = KDTree(np.array(self.keypoints))
        if len(self.keypoints) < 2:
            return self._exact(kpts, max_error)
        d, i = self._tree.query(kpts, k=2, distance_upper_bound=max_error * (1 + 1e-6) + 1e-9)
        dist, ids = d[:, 0], np.asarray(i[:, 0], dtype=np.int64)
        unsure = (np.isfinite(d[:, 1]) & (d[:, 1] <= d[:, 0] * (1 + 1e-9))) | \
            (np.abs(dist - max_error) <= 1e-9 * max(1.0, max_error))
        ids[~(dist <= max_error)] = -1
        if unsure.any():
            ids[unsure] = self._exact(np.asarray(kpts)[unsure], max_error)
        return ids


class Quantizer:
    """Incremental cell/sub-bin state of one image being quantized (hloc ``assign_keypoints(update=True)``).

    Cell ids are assigned immediately (needed for ``matches0``); sub-bin contributions are buffered and reduced on
    ``consolidate`` (automatically when the buffer grows, and at ``finalize``).
    """

    def __init__(self, acc_dtype=np.float32, buffer_limit: int = 2_000_000):
        self.acc_dtype = np.dtype(acc_dtype)
        self.buffer_limit = buffer_limit
        self.n_cells = 0
        self._keys = np.zeros(0, np.uint64)  # sorted cell keys
        self._ids = np.zeros(0, np.int64)  # their ids
        self._seq = 0  # running position in the contribution stream
        self._buf: list[tuple] = []
        self._buf_len = 0
        # consolidated (cell, sub-bin) combos
        self._c_cell = np.zeros(0, np.int64)
        self._c_bkey = np.zeros(0, np.uint64)
        self._c_bxy = np.zeros((0, 2), np.float32)
        self._c_sum = np.zeros(0, self.acc_dtype)
        self._c_first = np.zeros(0, np.int64)
        self._c_py = np.zeros(0, bool)  # sum is still a Python float (seed weights only)

    def _cell_ids(self, keys: np.ndarray) -> np.ndarray:
        u, first, inv = np.unique(keys, return_index=True, return_inverse=True)
        pos = np.searchsorted(self._keys, u)
        found = pos < len(self._keys)
        found[found] = self._keys[pos[found]] == u[found]
        ids_u = np.empty(len(u), np.int64)
        ids_u[found] = self._ids[pos[found]]
        new = np.flatnonzero(~found)
        if len(new):
            new = new[np.argsort(first[new], kind="stable")]
            ids_u[new] = self.n_cells + np.arange(len(new))
            self.n_cells += len(new)
            srt = np.sort(new)  # u is sorted, so inserting in u order keeps self._keys sorted
            self._keys = np.insert(self._keys, pos[srt], u[srt])
            self._ids = np.insert(self._ids, pos[srt], ids_u[srt])
        return ids_u[inv.reshape(-1)]

    def assign(self, kpts: np.ndarray, max_error: float, cell_size: float | None = None,
               weights: np.ndarray | None = None) -> np.ndarray:
        """Quantize raw keypoints into cells, add ``weights`` (None: Python 1.0) to their sub-bins; return cell ids."""
        n = len(kpts)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        ps = cell_size if cell_size is not None else max_error
        ps = max(ps, max_error)
        ids = self._cell_ids(coord_keys(to_cpts(kpts, ps)))
        bpts = np.asarray(to_cpts(kpts, int(max_error)), dtype=np.float32)
        py = weights is None
        if py:
            w = np.ones(n, self.acc_dtype)
        else:
            w = np.asarray(weights)
        self._buf.append((ids, coord_keys(bpts), bpts, w, np.full(n, py), self._seq))
        self._seq += n
        self._buf_len += n
        if self._buf_len >= self.buffer_limit:
            self.consolidate()
        return ids

    def consolidate(self) -> None:
        """Reduce buffered contributions into the (cell, sub-bin) table with hloc's sequential sums."""
        if not self._buf:
            return
        ns = len(self._c_cell)
        cell = np.concatenate([self._c_cell] + [b[0] for b in self._buf])
        bkey = np.concatenate([self._c_bkey] + [b[1] for b in self._buf])
        bxy = np.concatenate([self._c_bxy] + [b[2] for b in self._buf])
        w = np.concatenate([b[3] for b in self._buf]).astype(self.acc_dtype, copy=False)
        py = np.concatenate([self._c_py] + [b[4] for b in self._buf])
        pos = np.concatenate([self._c_first] + [s + np.arange(len(b[0])) for *b, s in self._buf])
        self._buf, self._buf_len = [], 0
        ub, binv = np.unique(bkey, return_inverse=True)
        key = cell * np.int64(len(ub)) + binv.reshape(-1)
        uk, first, inv = np.unique(key, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        acc = np.zeros(len(uk), self.acc_dtype)
        acc[inv[:ns]] = self._c_sum  # existing combos are unique: plain assignment keeps their sums
        np.add.at(acc, inv[ns:], w)  # sequential, in contribution order
        nonpy = np.zeros(len(uk), bool)
        nonpy[inv[~py]] = True
        self._c_cell, self._c_bkey, self._c_bxy = cell[first], bkey[first], bxy[first]
        self._c_sum, self._c_first, self._c_py = acc, pos[first], ~nonpy

    def finalize(self, max_kps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Winning sub-bin per cell -> ``(keypoints float32 (K, 2), score (K,))``; top ``max_kps`` if truthy."""
        self.consolidate()
        cell, total, first = self._c_cell, self._c_sum, self._c_first
        best = np.full(self.n_cells, -np.inf, dtype=total.dtype)
        np.maximum.at(best, cell, total)
        cand = np.flatnonzero(total == best[cell])
        earliest = np.full(self.n_cells, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(earliest, cell[cand], first[cand])  # ties: first-inserted sub-bin (Counter.most_common)
        win = np.empty(self.n_cells, dtype=np.int64)
        is_win = first[cand] == earliest[cell[cand]]
        win[cell[cand[is_win]]] = cand[is_win]
        kps = self._c_bxy[win].astype(np.float32)
        py = self._c_py[win]
        score = self._c_sum[win].astype(np.float64 if py.any() else self.acc_dtype)
        if max_kps:
            top = np.argsort(score)[::-1][:min(max_kps, len(kps))]
            kps, score = kps[top], score[top]
        if len(kps) == 0:  # project decision: (0, 2) keypoints, not hloc's (0,) quirk
            kps, score = np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
        return kps, score


def sort_pairs(pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """hloc's aggregation order: by min(#pairs of name0, #pairs of name1), then the pair (images finish early)."""
    per_image = Counter(chain.from_iterable(pairs))
    return [p for _, p in sorted(zip([min(per_image[a], per_image[b]) for a, b in pairs], pairs))]


class LRU(OrderedDict):
    """Small cache of ``FixedKeypoints`` (their KD-trees) for the re-assignment pass."""

    def __init__(self, build, maxsize: int = 512):
        super().__init__()
        self.build, self.maxsize = build, maxsize

    def get_item(self, key):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = self.build(key)
        if len(self) > self.maxsize:
            self.popitem(last=False)
        return value


def aggregate(pairs: Sequence[tuple[str, str]],
              read_raw: Callable[[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]], required: set[str],
              fixed: dict[str, np.ndarray], max_error: float, cell_size: float | None, max_kps: int | None = None,
              seeds: dict[str, tuple[np.ndarray, np.ndarray | None]] | None = None, progress: Any = None,
              on_finished: Callable[[str, np.ndarray, np.ndarray], None] | None = None
              ) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[tuple[str, str], tuple[np.ndarray, ...]]]:
    """hloc ``aggregate_matches`` over ``pairs`` (already in aggregation order).

    ``read_raw(name0, name1) -> (kpts0, kpts1, scores)``; ``fixed``: keypoints of reference images; ``seeds``:
    existing keypoints of re-quantized images with their weights (None = 1.0). Returns ``(keypoints, matches0)``:
    ``{name: (kps, score)}`` for every required image, in finishing order, and, when ``max_kps is None``, the
    ``(matches0, matching_scores0)`` of every pair (otherwise ``{}``; they are rebuilt by ``assign_matches``).
    ``on_finished(name, kps, score)`` is called as soon as an image has seen all its pairs.
    """
    seeds = seeds or {}
    remaining = Counter(chain.from_iterable(pairs))
    fixed_kp = {name: FixedKeypoints(kps) for name, kps in fixed.items()}
    quant: dict[str, Quantizer] = {}
    done: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    matches: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}

    def quantizer(name, dtype):
        q = quant.get(name)
        if q is None:
            q = quant[name] = Quantizer(np.result_type(dtype, np.float32))
            if name in seeds:
                kps, w = seeds[name]
                q.assign(np.asarray(kps), max_error, cell_size, w)
        return q

    for name0, name1 in pairs:
        kpts0, kpts1, scores = read_raw(name0, name1)
        assert len(kpts0) == len(scores) == len(kpts1), (name0, name1)
        update0, update1 = name0 in required, name1 in required
        if update0 and not update1 and max_kps is None:
            max_error0 = cell_size0 = 0.0  # localization mode: raw query keypoints (assumes query = name0)
        else:
            max_error0, cell_size0 = max_error, cell_size
        ids = []
        for name, kpts, upd, me, cs in ((name0, kpts0, update0, max_error0, cell_size0),
                                        (name1, kpts1, update1, max_error, cell_size)):
            if upd:
                ids.append(quantizer(name, scores.dtype).assign(kpts, me, cs, scores))
            else:
                ref = fixed_kp.get(name)
                if ref is None:
                    ref = fixed_kp[name] = FixedKeypoints(np.zeros((0, 2), np.float32))
                ids.append(ref.assign(kpts, me))
        if max_kps is None:
            matches[(name0, name1)] = kpids_to_matches0(ids[0], ids[1], scores)
        for name in (name0, name1):
            remaining[name] -= 1
            if remaining[name] > 0 or name not in required:
                continue
            q = quant.pop(name, None) or quantizer(name, np.float32)
            quant.pop(name, None)  # quantizer() above may have re-created it
            done[name] = q.finalize(max_kps)
            if on_finished is not None:
                on_finished(name, *done[name])
        if progress is not None:
            progress.update(1)
    for name in required:  # images in no pair (only seeds) are not written, as in hloc
        quant.pop(name, None)
    return done, matches


def assign_matches(kpts0: np.ndarray, kpts1: np.ndarray, scores: np.ndarray, ref0: FixedKeypoints,
                   ref1: FixedKeypoints, max_error: float) -> tuple[np.ndarray, np.ndarray]:
    """Re-snap one pair's raw matches to final keypoints within ``max_error`` (hloc ``assign_matches``)."""
    return kpids_to_matches0(ref0.assign(kpts0, max_error), ref1.assign(kpts1, max_error), scores)


"""A fast, deterministic stand-in for the dense matcher, and small image scenes (shared by the matching tests).

``FakeDense`` follows the hloc dense-matcher contract: ``{"image0", "image1"}`` (1, 1, H, W) ->
unbatched ``keypoints0`` (sub-pixel, "refined"), ``keypoints1`` (half-integer lattice), ``scores``. Its output is
a pure function of the two images, so reruns are reproducible; a (nearly) black image gives zero matches.
Use it with ``conf["model"] = {"name": "tests.test_matching_fakes:FakeDense", ...}``.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import torch


class FakeDense:
    calls = 0

    def __init__(self, conf: dict):
        self.conf = conf
        self.n = int(conf.get("n", 400))
        self.sleep = float(conf.get("sleep", 0.0))

    def __call__(self, data: dict) -> dict:
        type(self).calls += 1
        if self.sleep:
            time.sleep(self.sleep)
        im0, im1 = data["image0"], data["image1"]
        if float(im0.mean()) < 0.02 or float(im1.mean()) < 0.02:
            z = torch.zeros((0, 2))
            return {"keypoints0": z, "keypoints1": z.clone(), "scores": torch.zeros(0)}
        h0, w0 = im0.shape[-2:]
        h1, w1 = im1.shape[-2:]
        seed = int(float(im0.double().sum()) * 997 + float(im1.double().sum()) * 31) % 2**31
        g = torch.Generator().manual_seed(seed)
        n = self.n
        # clustered refined keypoints (so cells collect several matches), lattice keypoints on the other side
        centres = torch.rand(n // 8 + 1, 2, generator=g) * torch.tensor([w0 - 1.0, h0 - 1.0])
        k0 = centres[torch.randint(0, len(centres), (n,), generator=g)] + torch.randn(n, 2, generator=g)
        k0 = k0.clamp(torch.tensor([-0.5, -0.5]), torch.tensor([w0 - 0.5, h0 - 0.5]))
        k1 = torch.stack([torch.randint(0, int(w1), (n,), generator=g),
                          torch.randint(0, int(h1), (n,), generator=g)], -1).float() + 0.5
        scores = torch.rand(n, generator=g) * 0.9 + 0.1
        return {"keypoints0": k0.float(), "keypoints1": k1, "scores": scores.float()}


def fake_conf(base: str = "vmatcher_aachen", resize_max: int = 96, **model) -> dict:
    from vmatcher_hloc.matching.confs import get_conf

    conf = get_conf(base)
    conf["model"] = {"name": "tests.test_matching_fakes:FakeDense", **model}
    conf["preprocessing"]["resize_max"] = resize_max
    return conf


def make_scene(root: Path, names, size=(120, 100), black=()) -> Path:
    """Write textured PNGs (distinct per name) under ``root``; names may contain sub-folders and spaces."""
    root.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        rng = np.random.default_rng(i + 1)
        img = (cv2.GaussianBlur(rng.uniform(0, 255, (size[1], size[0])), (0, 0), 2) * 1.5).clip(0, 255)
        if name in black:
            img[:] = 0
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(path), img.astype(np.uint8))
    return root


def write_pairs_file(path: Path, pairs) -> Path:
    from vmatcher_hloc.pairs import write_pairs

    write_pairs(pairs, path)
    return path

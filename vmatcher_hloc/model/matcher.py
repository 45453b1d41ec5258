"""VMatcher: VGG backbone -> hybrid Mamba/attention stack on 1/8 tokens -> coarse matching -> fine refinement.

Parameter names equal the official state_dict, so official checkpoints load with ``strict=True``.
``forward`` returns the reference implementation's output keys.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import VMatcherConfig
from .backbone import VGGBackbone
from .blocks import RMSNorm, build_blocks, run_blocks
from .coarse import CoarseMatching
from .common import GridSize, ScratchBuffers, map_pair, map_to_tokens, needs_grad
from .fine import FineMatching, FinePreprocess


def check_image_size(image: torch.Tensor, name: str) -> None:
    if image.ndim != 4 or image.shape[1] != 1:
        raise ValueError(f"{name} must be a (B, 1, H, W) grayscale tensor, got shape {tuple(image.shape)}")
    h, w = image.shape[-2:]
    if h % 8 or w % 8:
        raise ValueError(f"{name} is {h}x{w}: VMatcher needs height and width that are multiples of 8")
    if h < 32 or w < 32:
        raise ValueError(f"{name} is {h}x{w}: VMatcher needs at least 32 px per side")


def _check_valid(valid: GridSize | None, full: GridSize, name: str) -> GridSize:
    if valid is None:
        return full
    valid = (int(valid[0]), int(valid[1]))
    if not (0 < valid[0] <= full[0] and 0 < valid[1] <= full[1]):
        raise ValueError(f"{name}={valid} must lie within the coarse grid {full} (and not be empty)")
    return valid


def _pad_tokens(tokens: torch.Tensor, hw: GridSize, full: GridSize) -> torch.Tensor:
    """(B, h*w, C) tokens of the top-left h x w of a grid -> (B, H*W, C), zeros outside."""
    if tuple(hw) == tuple(full):
        return tokens
    out = tokens.new_zeros(tokens.shape[0], full[0], full[1], tokens.shape[-1])
    out[:, :hw[0], :hw[1]] = tokens.view(tokens.shape[0], hw[0], hw[1], -1)
    return out.view(tokens.shape[0], full[0] * full[1], -1)


def _nan_to_zero(x: torch.Tensor) -> torch.Tensor:
    """NaN -> 0, infinities kept; a finite sum (one reduction, no temporary) proves there is no NaN."""
    if torch.isfinite(x.sum()) or not torch.isnan(x).any():
        return x
    return torch.nan_to_num(x, nan=0.0, posinf=torch.inf, neginf=-torch.inf)


def _rows(x: torch.Tensor | float, start: int, count: int) -> torch.Tensor | float:
    """Rows [start, start + count) of a per-match tensor; a float scale as it is."""
    return x[start:start + count] if isinstance(x, torch.Tensor) else x


class VMatcher(nn.Module):
    def __init__(self, config: VMatcherConfig | None = None):
        super().__init__()
        self.config = config = config or VMatcherConfig()
        d_model = config.mamba.d_model
        if d_model != config.backbone.block_dims[2]:
            raise ValueError("d_model must equal the last backbone width (there is no projection)")
        self.backbone = VGGBackbone()
        self.vim_layers = build_blocks(config)
        self.norm_i = RMSNorm(d_model, config.mamba.norm_eps)
        self.norm_f = RMSNorm(d_model, config.mamba.norm_eps)
        self.fine_preprocess = FinePreprocess(config.backbone.block_dims, config.fine.fine_window_size)
        self.coarse_matching = CoarseMatching(config.coarse)
        self.fine_matching = FineMatching(config.fine)
        ScratchBuffers().share(self)  # one set of kept large intermediates for the whole model

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        ScratchBuffers().share(self)  # a copy or an unpickled model shares one set again

    def encode(self, image0: torch.Tensor, image1: torch.Tensor, valid_hw0: GridSize | None = None,
               valid_hw1: GridSize | None = None, features: tuple[dict, dict] | None = None) -> dict:
        """Backbone and layer stack -> coarse features after ``norm_f`` (fp32) and the fine backbone taps.

        ``valid_hw0``/``valid_hw1``: the coarse grid of the unpadded top-left region of zero-padded inputs
        (training on padded MegaDepth images): the stack then runs on that region only and its output is
        zero-padded back to the full grid, as the reference does when ``mask0``/``mask1`` are given.
        ``features``: the two images' backbone outputs, when already computed (a cache of them).
        """
        for name, image in (("image0", image0), ("image1", image1)):
            check_image_size(image, name)
        feats0, feats1 = features if features is not None else map_pair(self.backbone, image0, image1)
        hw0_c, hw1_c = tuple(feats0["feats_c"].shape[2:]), tuple(feats1["feats_c"].shape[2:])
        valid0, valid1 = (_check_valid(v, hw, name) for v, hw, name in
                          ((valid_hw0, hw0_c, "valid_hw0"), (valid_hw1, hw1_c, "valid_hw1")))
        x0, x1 = map_pair(lambda f: self.norm_i(map_to_tokens(f)), feats0["feats_c"][..., :valid0[0], :valid0[1]],
                          feats1["feats_c"][..., :valid1[0], :valid1[1]])
        feat_c0, feat_c1 = run_blocks(self.vim_layers, self.norm_f, x0, x1, valid0, valid1)
        feat_c0, feat_c1 = _pad_tokens(feat_c0, valid0, hw0_c), _pad_tokens(feat_c1, valid1, hw1_c)
        if self.config.replace_nan:
            feat_c0, feat_c1 = _nan_to_zero(feat_c0), _nan_to_zero(feat_c1)
        stride = self.config.backbone.resolution_ratio
        return {
            "bs": image0.shape[0], "hw0_i": tuple(image0.shape[2:]), "hw1_i": tuple(image1.shape[2:]),
            "hw0_c": hw0_c, "hw1_c": hw1_c,
            "hw0_f": (hw0_c[0] * stride, hw0_c[1] * stride), "hw1_f": (hw1_c[0] * stride, hw1_c[1] * stride),
            "feat_c0": feat_c0, "feat_c1": feat_c1,
            "feats_x2": (feats0["feats_x2"], feats1["feats_x2"]),
            "feats_x1": (feats0["feats_x1"], feats1["feats_x1"]),
        }

    def fine_windows(self, enc: dict, b_ids: torch.Tensor, i_ids: torch.Tensor,
                     j_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Fine feature windows (M, 64, 64) and (M, 100, 64) for the given coarse matches."""
        scale = enc["feat_c0"].shape[-1] ** 0.5  # coarse features are divided by sqrt(256) first (upstream)
        win0, win1 = self.fine_preprocess(enc["feat_c0"] / scale, enc["feat_c1"] / scale, enc["feats_x2"],
                                          enc["feats_x1"], enc["hw0_c"], enc["hw1_c"], b_ids, i_ids, j_ids)
        if self.config.replace_nan:
            win0, win1 = _nan_to_zero(win0), _nan_to_zero(win1)
        return win0, win1

    def forward(self, image0: torch.Tensor, image1: torch.Tensor, scale0: torch.Tensor | None = None,
                scale1: torch.Tensor | None = None, return_conf_matrix: bool = True,
                return_fine_matrices: bool = False, features: tuple[dict, dict] | None = None) -> dict:
        """Match a batch of image pairs (B, 1, H, W) in [0, 1]; H, W multiples of 8 (sizes may differ).

        ``scale0``/``scale1`` (B, 2) map keypoints to original pixels as upstream (x * scale).
        Final matches: ``mkpts0_f``, ``mkpts1_f`` (M, 2, x/y), ``mconf`` (M,), batch index ``m_bids``.
        ``return_conf_matrix=False`` skips the (B, L, S) ``conf_matrix`` (blockwise coarse matching, same
        matches; what inference uses). ``return_fine_matrices=True`` adds the fine stage's ``conf_matrix_f``
        and ``sim_matrix_ff`` (same matches). ``features``: the backbone outputs of both images, when known
        (:meth:`encode`).
        """
        data = self.encode(image0, image1, features=features)
        feat_c0, feat_c1 = data.pop("feat_c0"), data.pop("feat_c1")
        data.update(self.coarse_matching(feat_c0, feat_c1, data["hw0_i"], data["hw0_c"], data["hw1_c"],
                                         scale0, scale1, return_conf_matrix))
        fine_scale = data["hw0_i"][0] / data["hw0_f"][0]
        s0 = fine_scale * scale0[data["b_ids"]] if scale0 is not None else fine_scale
        s1 = fine_scale * scale1[data["b_ids"]] if scale1 is not None else fine_scale
        if return_fine_matrices or needs_grad(feat_c0, feat_c1):
            data["feat_c0"], data["feat_c1"] = feat_c0, feat_c1
            win0, win1 = self.fine_windows(data, data["b_ids"], data["i_ids"], data["j_ids"])
            data.update(self.fine_matching(win0, win1, data["mkpts0_c"], data["mkpts1_c"], s0, s1,
                                           return_matrices=return_fine_matrices))
        else:
            data.update(self._fine_in_blocks(data, feat_c0, feat_c1, s0, s1))
        for key in ("feat_c0", "feat_c1", "feats_x2", "feats_x1"):
            data.pop(key, None)
        data["W"] = self.config.fine.fine_window_size
        return data

    def _fine_in_blocks(self, data: dict, feat_c0: torch.Tensor, feat_c1: torch.Tensor,
                        s0: torch.Tensor | float, s1: torch.Tensor | float) -> dict[str, torch.Tensor]:
        """Inference: the fine stage ``fine_matching.block`` matches at a time (windows, then their matching),
        with the same results as all at once; the windows of all matches (~400 MB at 1024 px) are never
        held, and each block's are matched while they are still in cache."""
        scale = feat_c0.shape[-1] ** 0.5  # coarse features are divided by sqrt(256) first (upstream)
        half0, half1 = self.fine_preprocess.half_maps(feat_c0 / scale, feat_c1 / scale, data["feats_x2"],
                                                      data["feats_x1"], data["hw0_c"], data["hw1_c"],
                                                      cells=(data["b_ids"], data["i_ids"], data["j_ids"]))
        del data["feats_x2"], data["feats_x1"]
        step = self.fine_matching.block
        parts = []
        for k in range(0, max(len(data["b_ids"]), 1), step):
            ids = {key: data[key][k:k + step] for key in ("b_ids", "i_ids", "j_ids", "mkpts0_c", "mkpts1_c")}
            win0, win1 = self.fine_preprocess.windows(half0, half1, data["hw0_c"], data["hw1_c"], ids["b_ids"],
                                                      ids["i_ids"], ids["j_ids"])
            if self.config.replace_nan:
                win0, win1 = _nan_to_zero(win0), _nan_to_zero(win1)
            parts.append(self.fine_matching(win0, win1, ids["mkpts0_c"], ids["mkpts1_c"], _rows(s0, k, step),
                                            _rows(s1, k, step), return_matrices=False))
        return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}

    def fuse(self) -> "VMatcher":
        """Fold the backbone and fine-preprocess BNs into their convs for inference (exact up to rounding)."""
        self.eval()
        self.backbone.fuse()
        self.fine_preprocess.fuse()
        return self

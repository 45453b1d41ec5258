"""Fine stage (as ELoFTR): FPN-style fine features, window extraction and
two-stage refinement (pixel-level dual softmax, then a 3x3 soft-argmax on image 1 only)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..config import FineMatchingConfig
from .backbone import fuse_conv_bn
from . import kernels
from .common import GridSize, ScratchBuffers, conv_act, conv_add, fits, needs_grad, numpy_rows, tokens_to_map


def conv1x1(cin: int, cout: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, bias=False)


def conv3x3(cin: int, cout: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=1, bias=False)


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


def gather_windows(feature_map: torch.Tensor, b_ids: torch.Tensor, cell_ids: torch.Tensor, grid_w: int,
                   size: int, stride: int, pad: int) -> torch.Tensor:
    """Windows of ``size`` x ``size`` pixels at the given coarse cells -> (M, size*size, C), row-major.

    Equal to ``F.unfold(kernel=size, stride, padding=pad)`` followed by indexing, without unfolding
    every cell of the map.
    """
    if pad:
        feature_map = F.pad(feature_map, (pad, pad, pad, pad))
    rows = torch.div(cell_ids, grid_w, rounding_mode="floor") * stride
    cols = (cell_ids % grid_w) * stride
    offsets = torch.arange(size, device=feature_map.device)
    r = (rows[:, None] + offsets)[:, :, None]
    c = (cols[:, None] + offsets)[:, None, :]
    windows = feature_map.permute(0, 2, 3, 1)[b_ids[:, None, None], r, c]  # (M, size, size, C)
    return windows.reshape(len(cell_ids), size * size, -1)


def _source_pixels(first: torch.Tensor, size: int, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear up2 (align_corners=False) source indices and weights, (M, size, 2) each, for the
    full-resolution pixels first + 0..size-1 of a map whose half-resolution length is ``length``; pixels
    outside the map (the zero padding) get weight 0. Same source rule as torch: src = max(p / 2 - 1/4, 0)."""
    pixels = first[:, None] + torch.arange(size, device=first.device)
    src = ((pixels + 0.5) * 0.5 - 0.5).clamp(min=0)
    i0 = src.floor()
    frac = src - i0
    i0 = i0.long().clamp(max=length - 1)
    ids = torch.stack([i0, (i0 + 1).clamp(max=length - 1)], -1)
    inside = ((pixels >= 0) & (pixels <= 2 * length - 1)).float()
    weights = torch.stack([(1 - frac) * inside, frac * inside], -1)
    return ids, weights


def _windows_kernel(half: torch.Tensor, b_ids: torch.Tensor, cells: torch.Tensor, size: int, stride: int,
                    pad: int) -> torch.Tensor | None:
    """:func:`upsampled_windows` by the "fine" backend (bf16 or float32), or None where it does not apply.

    bf16: bit for bit torch's up2; float32: within 1-2 ulp of it (torch's vectorised sum order differs)."""
    if half.dtype not in (torch.bfloat16, torch.float32) or kernels.applies("fine", half) is None:
        return None
    _, channels, height, width = half.shape
    rows, row_w = _source_pixels(cells[0] * stride - pad, size, height)
    cols, col_w = _source_pixels(cells[1] * stride - pad, size, width)
    nhwc = half.permute(0, 2, 3, 1).contiguous()  # a view for a channels-last map
    out = torch.empty(len(b_ids), size, size, channels, dtype=half.dtype)
    if not kernels.run("fine", "windows", numpy_rows(nhwc).reshape(nhwc.shape), b_ids.numpy(), rows.numpy(),
                       row_w.numpy(), cols.numpy(), col_w.numpy(), numpy_rows(out).reshape(out.shape),
                       torch.get_num_threads()):
        return None
    return out.reshape(len(b_ids), size * size, channels)


def upsampled_windows(half: torch.Tensor, b_ids: torch.Tensor, cell_ids: torch.Tensor, grid_w: int,
                      size: int, stride: int, pad: int) -> torch.Tensor:
    """``gather_windows(up2(half), ...)`` without the full-resolution map (``half``: (B, C, H/2, W/2)).

    A window of ``size`` <= stride + 2 pixels only sees the 6 x 6 half-resolution pixels around its cell:
    up2 of that patch (edge pixels replicated, which is what up2's clamping does at the map border) is
    exact on its inner 10 x 10 pixels, which hold the window; pixels in the zero padding are zeroed.
    The M patches are gathered as one (6, 6, M * C) channels-last image, so that a single up2 call
    upsamples them all with the same kernel (and rounding) as the full map, vectorised over M * C
    (up2 over M separate 6 x 6 images spent most of its time in per-image overhead).
    """
    _, channels, height, width = half.shape
    m = len(cell_ids)
    if m == 0:
        return half.new_zeros(0, size * size, channels)
    cells = torch.stack([torch.div(cell_ids, grid_w, rounding_mode="floor"), cell_ids % grid_w])  # (2, M)
    if (windows := _windows_kernel(half, b_ids, cells, size, stride, pad)) is not None:
        return windows
    steps = torch.arange(6, device=half.device)
    limit = torch.tensor([height - 1, width - 1], device=half.device)[:, None, None]
    patch = torch.minimum((cells[:, None, :] * (stride // 2) - 1 + steps[None, :, None]).clamp(min=0),
                          limit)  # (2, 6, M): patch rows / columns per match
    patches = half.permute(0, 2, 3, 1)[b_ids[None, None, :], patch[0][:, None, :], patch[1][None, :, :]]
    image = patches.reshape(1, 6, 6, m * channels).permute(0, 3, 1, 2)  # (1, M*C, 6, 6), channels-last
    up = _up2(image).permute(0, 2, 3, 1).reshape(12, 12, m, channels)
    start = 2 - pad  # the patch's up2 starts 2 pixels before the cell
    windows = up[start:start + size, start:start + size].permute(2, 0, 1, 3)  # (M, size, size, C)
    if pad:
        pixels = cells[..., None] * stride - pad + torch.arange(size, device=half.device)  # (2, M, size)
        inside = (pixels >= 0) & (pixels <= 2 * limit + 1)
        mask = inside[0][:, :, None] & inside[1][:, None, :]
        border = ~mask.flatten(1).all(1)  # only windows that reach into the zero padding need the mask
        if bool(border.any()):
            windows = windows.contiguous()
            windows[border] = windows[border] * mask[border][..., None].to(windows.dtype)
    return windows.reshape(m, size * size, channels)


# half_map_at instead of half_map where an image has at most one window per this many half-resolution pixels
# (benchmarks/bench_fine_crops.py, 1024x768, 2-core fp32 CPU: 0.53-0.57x the dense time at 250-500 windows,
# 0.74x at 128 pixels per window, break-even near 80)
CROP_PIXELS_PER_WINDOW = 128


def crops_pay(feats_x1: torch.Tensor, windows: int) -> bool:
    """Whether :meth:`FinePreprocess.half_map_at` runs for ``windows`` windows on this (B, C, H/2, W/2) tap:
    float32 inference on the CPU without autocast (its convs have no bf16 rounding policy), few windows."""
    if feats_x1.device.type != "cpu" or feats_x1.dtype != torch.float32 or torch.is_autocast_enabled("cpu"):
        return False
    if needs_grad(feats_x1) or windows == 0:
        return False
    return windows * CROP_PIXELS_PER_WINDOW <= feats_x1.shape[0] * feats_x1.shape[2] * feats_x1.shape[3]


def conv1x1_add_up2(conv: nn.Conv2d, x: torch.Tensor, y: torch.Tensor,
                    buffer: torch.Tensor | None = None) -> torch.Tensor:
    """``conv(x) + up2(y)`` (``conv``: 1x1, no bias; ``y`` at half ``x``'s size). Where the "fine" backend
    applies (float32 channels-last inference, no autocast) one GEMM writes the conv into ``buffer`` (or a new
    tensor) and the kernel adds up2(y) in place: the full-size up2 map is never built (it cost more than the
    conv), and a kept ``buffer`` is not page-faulted in again. Elsewhere ``conv_add(conv, x, up2(y))``."""
    n, cin, height, width = x.shape
    cout = conv.out_channels
    fast = (kernels.applies("fine", x, y, conv.weight) is not None and not torch.is_autocast_enabled("cpu")
            and x.dtype == y.dtype == conv.weight.dtype == torch.float32 and conv.bias is None
            and conv.kernel_size == (1, 1) and conv.groups == 1 and y.shape == (n, cout, height // 2, width // 2)
            and height % 2 == 0 and width % 2 == 0 and x.is_contiguous(memory_format=torch.channels_last)
            and y.is_contiguous(memory_format=torch.channels_last))
    if fast:
        shape = (n, cout, height, width)
        out = buffer if fits(buffer, shape, torch.float32) else torch.empty(shape, memory_format=torch.channels_last)
        out_hwc = out.permute(0, 2, 3, 1)
        torch.mm(x.permute(0, 2, 3, 1).reshape(-1, cin), conv.weight.view(cout, cin).t(),
                 out=out_hwc.view(-1, cout))
        y_hwc = y.permute(0, 2, 3, 1)
        if all(kernels.run("fine", "add_up2", y_hwc[b].numpy(), out_hwc[b].numpy(), torch.get_num_threads())
               for b in range(n)):
            return out
    return conv_add(conv, x, _up2(y))


def conv_float_output(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)``; where CPU autocast (or ``x``) is bf16 / fp16, the float32 conv of the operands rounded to
    that dtype, whose result is not rounded (the fine features' rounding moves stage-1 argmaxes)."""
    low = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    if x.device.type != "cpu" or low not in (torch.bfloat16, torch.float16) or conv.padding_mode != "zeros":
        return conv_act(conv, x, "none")
    with torch.autocast("cpu", enabled=False):
        bias = None if conv.bias is None else conv.bias.to(low).float()
        return F.conv2d(x.to(low).float(), conv.weight.to(low).float(), bias, conv.stride, conv.padding,
                        conv.dilation, conv.groups)


def conv_bn_leaky_conv(seq: nn.Sequential, x: torch.Tensor, float_output: bool = False,
                       hidden_buffer: torch.Tensor | None = None) -> torch.Tensor:
    """``layer*_outconv2``: conv3x3 -> BN (Identity after :meth:`FinePreprocess.fuse`) -> LeakyReLU -> conv3x3;
    ``float_output``: the last conv by :func:`conv_float_output`; ``hidden_buffer``: where the Winograd path
    may write the hidden map (:func:`~.common.winograd_conv3x3`)."""
    if isinstance(seq[1], nn.Identity):  # BN fused into the conv: conv + LeakyReLU as one kernel
        hidden = conv_act(seq[0], x, "leaky_relu", seq[2].negative_slope, hidden_buffer)
    else:
        hidden = seq[2](seq[1](seq[0](x)))
    return conv_float_output(seq[3], hidden) if float_output else conv_act(seq[3], hidden, "none")


class FinePreprocess(nn.Module):
    """Fuses coarse (1/8), 1/4 and 1/2 backbone maps into a full-resolution 64-channel map per image."""

    def __init__(self, block_dims: tuple[int, int, int] = (64, 128, 256), window: int = 8):
        super().__init__()
        d1, d2, d3 = block_dims
        self.window = window
        self.layer3_outconv = conv1x1(d3, d3)
        self.layer2_outconv = conv1x1(d2, d3)
        self.layer2_outconv2 = nn.Sequential(conv3x3(d3, d3), nn.BatchNorm2d(d3), nn.LeakyReLU(), conv3x3(d3, d2))
        self.layer1_outconv = conv1x1(d1, d2)
        self.layer1_outconv2 = nn.Sequential(conv3x3(d2, d2), nn.BatchNorm2d(d2), nn.LeakyReLU(), conv3x3(d2, d1))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        self.scratch = ScratchBuffers()

    def __getstate__(self) -> dict:
        return {**self.__dict__, "scratch": ScratchBuffers()}  # kept intermediates are no part of a copy

    def half_map(self, feat_c: torch.Tensor, feats_x2: torch.Tensor, feats_x1: torch.Tensor) -> torch.Tensor:
        """The fine map before its last up2: (B, 64, H/2, W/2)."""
        get = self.scratch.for_inputs(feat_c, feats_x2, feats_x1)  # kept intermediates (fp32 CPU inference)
        levels = []
        for tap, seq in ((feats_x2, self.layer2_outconv2), (feats_x1, self.layer1_outconv2)):
            shape = (tap.shape[0], seq[0].in_channels, *tap.shape[2:])
            levels.append((tap, seq, get("a", shape), get("b", shape)))  # the sum in slot a, the hidden map in b
        (tap2, seq2, sum2, hidden2), (tap1, seq1, sum1, hidden1) = levels
        x2 = conv_bn_leaky_conv(seq2, conv1x1_add_up2(self.layer2_outconv, tap2, self.layer3_outconv(feat_c), sum2),
                                hidden_buffer=hidden2)
        # the fine features in float32 under bf16 autocast: their bf16 rounding moves stage-1 pixels
        return conv_bn_leaky_conv(seq1, conv1x1_add_up2(self.layer1_outconv, tap1, x2, sum1), float_output=True,
                                  hidden_buffer=hidden1)

    def half_map_at(self, feat_c: torch.Tensor, feats_x2: torch.Tensor, feats_x1: torch.Tensor,
                    b_ids: torch.Tensor, cell_ids: torch.Tensor, grid_w: int, block: int = 256) -> torch.Tensor:
        """:meth:`half_map` at the 6 x 6 half-resolution pixels the windows at these cells read, zeros
        elsewhere (float32, no autocast). The quarter-resolution half runs dense; the half-resolution convs
        run on one 10 x 10 crop per window (the 6 x 6 and the two 3x3 convs' margin), batched, with the map's
        zero padding outside it: far fewer FLOPs when the windows are few (:data:`CROP_PIXELS_PER_WINDOW`)."""
        y = conv_bn_leaky_conv(self.layer2_outconv2,
                               conv_add(self.layer2_outconv, feats_x2, _up2(self.layer3_outconv(feat_c))))
        height, width = feats_x1.shape[2:]
        rows = torch.div(cell_ids, grid_w, rounding_mode="floor")
        cols = cell_ids % grid_w
        per_cell = width // grid_w  # half-resolution pixels per coarse cell
        first_r, first_c = rows * per_cell - 3, cols * per_cell - 3  # crop = first .. first + 9
        r_ids, r_w = _source_pixels(first_r, 10, y.shape[2])  # up2 sources, weight 0 outside the map
        c_ids, c_w = _source_pixels(first_c, 10, y.shape[3])
        y_hwc, x_hwc = y.permute(0, 2, 3, 1), feats_x1.permute(0, 2, 3, 1)
        conv1, norm, act, conv2 = self.layer1_outconv2
        out = feats_x1.new_zeros(feats_x1.shape[0], height, width, conv2.out_channels)
        steps = torch.arange(10)
        for k in range(0, len(cell_ids), block):
            b, fr, fc = b_ids[k:k + block], first_r[k:k + block], first_c[k:k + block]
            m = len(b)
            up = sum((r_w[k:k + block, :, u, None, None] * c_w[k:k + block, None, :, v, None])
                     * y_hwc[b[:, None, None], r_ids[k:k + block, :, None, u], c_ids[k:k + block, None, :, v]]
                     for u in (0, 1) for v in (0, 1))  # (m, 10, 10, C): up2 of the quarter map on the crop
            pr, pc = fr[:, None] + steps, fc[:, None] + steps  # (m, 10) crop rows / columns
            inside = (((pr >= 0) & (pr < height))[:, :, None] & ((pc >= 0) & (pc < width))[:, None, :]).float()
            taps = x_hwc[b[:, None, None], pr.clamp(0, height - 1)[:, :, None], pc.clamp(0, width - 1)[:, None, :]]
            taps = taps * inside[..., None]
            z = F.conv2d(taps.permute(0, 3, 1, 2), self.layer1_outconv.weight) + up.permute(0, 3, 1, 2)
            hidden = act(norm(F.conv2d(z, conv1.weight, conv1.bias))) * inside[:, None, 1:-1, 1:-1]
            patch = F.conv2d(hidden, conv2.weight, conv2.bias).permute(0, 2, 3, 1)  # (m, 6, 6, C): rows fr+2..
            rows6 = pr[:, 2:8].clamp(0, height - 1)
            cols6 = pc[:, 2:8].clamp(0, width - 1)
            local_r, local_c = rows6 - (fr[:, None] + 2), cols6 - (fc[:, None] + 2)  # clamped pixels, in the patch
            values = patch[torch.arange(m)[:, None, None], local_r[:, :, None], local_c[:, None, :]]
            out[b[:, None, None], rows6[:, :, None], cols6[:, None, :]] = values
        return out.permute(0, 3, 1, 2)

    def fine_map(self, feat_c: torch.Tensor, feats_x2: torch.Tensor, feats_x1: torch.Tensor) -> torch.Tensor:
        """The full-resolution fine map (B, 64, H, W) (the windows are taken without building it)."""
        return _up2(self.half_map(feat_c, feats_x2, feats_x1))

    def forward(self, feat_c0: torch.Tensor, feat_c1: torch.Tensor, feats_x2: tuple, feats_x1: tuple,
                hw0_c: GridSize, hw1_c: GridSize, b_ids: torch.Tensor, i_ids: torch.Tensor,
                j_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Coarse tokens (already /16) + backbone taps -> windows (M, 64, C) and (M, 100, C)."""
        if len(b_ids) == 0:
            return self.windows(feat_c0, feat_c0, hw0_c, hw1_c, b_ids, i_ids, j_ids)
        half0, half1 = self.half_maps(feat_c0, feat_c1, feats_x2, feats_x1, hw0_c, hw1_c)
        return self.windows(half0, half1, hw0_c, hw1_c, b_ids, i_ids, j_ids)

    def half_maps(self, feat_c0: torch.Tensor, feat_c1: torch.Tensor, feats_x2: tuple, feats_x1: tuple,
                  hw0_c: GridSize, hw1_c: GridSize,
                  cells: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, ...]:
        """Both images' :meth:`half_map` from their coarse tokens (already /16) and backbone taps. Given the
        matches' ``cells`` = (b_ids, i_ids, j_ids), an image with few windows for its size gets
        :meth:`half_map_at` (the same values where the windows read, up to float32 rounding) instead."""
        # one image at a time, not map_pair's batch: the batched half-resolution maps exceed glibc's mmap
        # threshold and come back as fresh, page-faulting memory in every call
        maps = []
        for k, (feat_c, hw_c, x2, x1) in enumerate(((feat_c0, hw0_c, feats_x2[0], feats_x1[0]),
                                                    (feat_c1, hw1_c, feats_x2[1], feats_x1[1]))):
            grid = tokens_to_map(feat_c, hw_c)
            if cells is not None and crops_pay(x1, len(cells[0])):
                maps.append(self.half_map_at(grid, x2, x1, cells[0], cells[1 + k], hw_c[1]))
            else:
                maps.append(self.half_map(grid, x2, x1))
        return tuple(maps)

    def windows(self, half0: torch.Tensor, half1: torch.Tensor, hw0_c: GridSize, hw1_c: GridSize,
                b_ids: torch.Tensor, i_ids: torch.Tensor, j_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The matches' windows of the full-resolution maps: (M, W*W, C) of image 0, (M, (W+2)^2, C) of image 1."""
        w = self.window
        if len(b_ids) == 0:
            channels = self.layer1_outconv2[-1].out_channels
            empty = half0.new_empty(0, w * w, channels)
            return empty, half0.new_empty(0, (w + 2) ** 2, channels)
        stride = 2 * half0.shape[2] // hw0_c[0]
        win0 = upsampled_windows(half0, b_ids, i_ids, hw0_c[1], w, stride, pad=0)
        win1 = upsampled_windows(half1, b_ids, j_ids, hw1_c[1], w + 2, stride, pad=1)
        return win0, win1

    def fuse(self) -> None:
        """Fold the two BNs into the convs before them (inference only)."""
        assert not self.training, "BN fusion needs eval mode"
        for seq in (self.layer2_outconv2, self.layer1_outconv2):
            if not isinstance(seq[1], nn.Identity):
                seq[0], seq[1] = fuse_conv_bn(seq[0], seq[1]), nn.Identity()


def _pixel_offsets(window: int, device: torch.device) -> torch.Tensor:
    """(window*window, 2): pixel k -> (k % W - W//2 + 0.5, k // W - W//2 + 0.5), ELoFTR's grid."""
    k = torch.arange(window * window, device=device)
    return torch.stack([k % window, torch.div(k, window, rounding_mode="floor")], 1).float() - window // 2 + 0.5


SUBPIXEL_MODES = ("reference", "softargmax")


def window_softargmax(grid: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
                      temperature: float = 10.0) -> torch.Tensor:
    """Soft-argmax (x, y) in pixels over the 3x3 neighbourhood centred on (rows, cols) of ``grid``
    (P, H, W) of logits, softmax(logits / temperature). Index -1 wraps to the last row/column.

    With the stage-1 logits and the reference's stage-2 temperature (10), a peak sharp enough for the
    dual softmax (a gap of a few logits) still leaves the 3x3 expectation free to move."""
    d = torch.arange(-1, 2, device=grid.device)
    ids = torch.arange(len(grid), device=grid.device)[:, None, None]
    local = grid[ids, rows[:, None, None] + d[None, :, None], cols[:, None, None] + d[None, None, :]]
    heat = (local.float().reshape(-1, 9) / temperature).softmax(-1).reshape(-1, 3, 3)
    d = d.float()
    return torch.stack([(heat.sum(1) * d).sum(-1), (heat.sum(2) * d).sum(-1)], dim=-1)


class FineMatching(nn.Module):
    """No parameters. Stage 1 picks a pixel pair in the windows; stage 2 refines image 1 sub-pixel (the
    reference's 3x3 soft-argmax, or with ``subpixel="softargmax"`` one of stage 1's logits centred on its match)."""

    def __init__(self, cfg: FineMatchingConfig, block: int = 512):
        super().__init__()
        if cfg.subpixel not in SUBPIXEL_MODES:
            raise ValueError(f"unknown subpixel mode {cfg.subpixel!r}; choose one of {', '.join(SUBPIXEL_MODES)}")
        self.cfg = cfg
        self.block = block  # matches per block in the inference path (bounds the (M, 64, 100) temporaries)

    def similarities(self, win0: torch.Tensor, win1: torch.Tensor) -> dict[str, torch.Tensor]:
        """-> ``conf_matrix_f`` (M, WW, WW): dual softmax cropped to image 1's central window,
        ``sim_matrix_ff`` (M, WW, (W+2)^2): the last ``slicedim`` channels' similarity for stage 2, and
        ``sim_matrix_f`` (M, WW, (W+2)^2): the stage-1 logits (for the soft-argmax sub-pixel loss)."""
        d = self.cfg.local_regress_slicedim
        sim_ff = torch.bmm(win0[..., -d:], (win1[..., -d:] / d ** 0.5).transpose(1, 2)).float()
        sim_f = self.pixel_similarity(win0, win1)
        return {"conf_matrix_f": self._crop_dual_softmax(sim_f), "sim_matrix_ff": sim_ff, "sim_matrix_f": sim_f}

    def pixel_similarity(self, win0: torch.Tensor, win1: torch.Tensor) -> torch.Tensor:
        """Stage-1 similarities (M, W*W, (W+2)^2) in fp32, the logits of ``conf_matrix_f``."""
        c, d = win0.shape[-1], self.cfg.local_regress_slicedim
        f0, f1 = win0[..., :-d] / c ** 0.5, win1[..., :-d] / c ** 0.5  # divided by sqrt(C), not sqrt(C - d) (quirk)
        return torch.bmm(f0, f1.transpose(1, 2)).float()

    def _crop_dual_softmax(self, sim_f: torch.Tensor) -> torch.Tensor:
        m, ww, _ = sim_f.shape
        w = self.cfg.fine_window_size
        conf_f = sim_f.softmax(1) * sim_f.softmax(2)
        return conf_f.reshape(m, ww, w + 2, w + 2)[..., 1:-1, 1:-1].reshape(m, ww, ww)

    def _conf_f(self, win0: torch.Tensor, win1: torch.Tensor) -> torch.Tensor:
        return self._crop_dual_softmax(self.pixel_similarity(win0, win1))

    def softargmax_offsets(self, win0: torch.Tensor, win1: torch.Tensor, idx_l: torch.Tensor,
                           idx_r: torch.Tensor) -> torch.Tensor:
        """``subpixel="softargmax"``: (M, 2) offsets in [-1, 1] px of image 1's stage-1 pixel ``idx_r``: the
        soft-argmax (temperature ``local_regress_temperature``) of the stage-1 logits of image 0's pixel
        ``idx_l`` over the 3x3 centred on it; the padded 10x10 window gives every central pixel its neighbours."""
        m, w = len(win0), self.cfg.fine_window_size
        if m == 0:
            return win0.new_zeros(0, 2, dtype=torch.float32)
        c, d = win0.shape[-1], self.cfg.local_regress_slicedim
        with torch.autocast(win0.device.type, enabled=False):
            # (row / C) . win1 instead of (row / sqrt C) . (win1 / sqrt C): one row scaled, not all of win1
            # (the same bits where sqrt C is a power of two, as C = 64)
            rows = win0[torch.arange(m, device=win0.device), idx_l, None, :-d].float() / c
            grid = torch.bmm(rows, win1[..., :-d].float().transpose(1, 2)).reshape(m, w + 2, w + 2)
        return window_softargmax(grid, torch.div(idx_r, w, rounding_mode="floor") + 1, idx_r % w + 1,
                                 self.cfg.local_regress_temperature)

    def _stage1_blocks(self, win0: torch.Tensor, win1: torch.Tensor,
                       with_ff: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Inference: the stage-1 argmax (M,) of conf_matrix_f, built ``block`` matches at a time, and (with
        ``with_ff``) the one row of sim_matrix_ff that stage 2 reads, (M, 1, (W+2)^2); neither matrix is
        kept. The products run in fp32 even under bf16 autocast: bf16-rounded pixel similarities flip many
        stage-1 argmaxes, and these products are a small part of the forward."""
        d = self.cfg.local_regress_slicedim
        kernel = kernels.applies("fine", win0, win1) is not None
        with torch.autocast(win0.device.type, enabled=False):
            idx = torch.cat([self._stage1_argmax(win0[k:k + self.block].float(), win1[k:k + self.block].float(),
                                                 kernel) for k in range(0, len(win0), self.block)])
            if not with_ff:
                return idx, None
            idx_l = torch.div(idx, win0.shape[1], rounding_mode="floor")
            rows = win0[torch.arange(len(win0), device=win0.device), idx_l, -d:].float()
            sim_ff = torch.bmm(rows[:, None], (win1[..., -d:].float() / d ** 0.5).transpose(1, 2))
        return idx, sim_ff

    def _stage1_argmax(self, f0: torch.Tensor, f1: torch.Tensor, kernel: bool) -> torch.Tensor:
        """argmax of the flattened ``conf_matrix_f`` of one block; with ``kernel`` the dual softmax and
        the argmax run in one pass of the "fine" backend over the similarities (no softmax temporaries)."""
        if kernel:
            c, d = f0.shape[-1], self.cfg.local_regress_slicedim
            sim = torch.bmm(f0[..., :-d], f1[..., :-d].transpose(1, 2))  # the 1/sqrt(C)^2 goes to the kernel
            idx = torch.empty(len(f0), dtype=torch.long)
            if kernels.run("fine", "dual_softmax_argmax", sim.numpy(), 1.0 / c, self.cfg.fine_window_size, idx.numpy(),
                          torch.get_num_threads()):
                return idx
        return self._conf_f(f0, f1).flatten(1).argmax(1)

    def local_expectation(self, sim_ff: torch.Tensor, idx_l: torch.Tensor, idx_r: torch.Tensor) -> torch.Tensor:
        """Stage 2: soft-argmax over the 3x3 neighbourhood -> normalised (x, y) offsets in [-1, 1], (M, 2).

        ``idx_r`` indexes image 1's central 8x8 crop, but is used on the padded 10x10 grid without the +1
        shift, so the 3x3 window sits one pixel up-left and index -1 wraps to 9 (replicated quirk).
        """
        m = sim_ff.shape[0]
        w = self.cfg.fine_window_size
        if m == 0:
            return sim_ff.new_zeros(0, 2)
        grid = sim_ff.reshape(m, -1, w + 2, w + 2)[torch.arange(m, device=sim_ff.device), idx_l]
        # central-crop indices on the padded grid, no +1: centred one pixel up-left, -1 wraps (quirk)
        return window_softargmax(grid, torch.div(idx_r, w, rounding_mode="floor"), idx_r % w,
                                 self.cfg.local_regress_temperature)

    def forward(self, win0: torch.Tensor, win1: torch.Tensor, mkpts0_c: torch.Tensor, mkpts1_c: torch.Tensor,
                scale0: torch.Tensor | float = 1.0, scale1: torch.Tensor | float = 1.0,
                return_matrices: bool = True) -> dict[str, torch.Tensor]:
        """Windows + coarse keypoints -> stage-1 keypoints (``mkpts*_c``, overwritten as upstream) and
        final ``mkpts0_f`` / ``mkpts1_f``. ``scale*``: float or per-match (M, 2) factors.
        ``return_matrices=False`` (inference) leaves out ``conf_matrix_f`` / ``sim_matrix_ff`` and works in
        blocks of matches (same results)."""
        m, ww, _ = win0.shape
        w = self.cfg.fine_window_size
        if m == 0:
            empty = win0.new_zeros(0, 1, dtype=torch.long)
            out = {"mkpts0_c": mkpts0_c, "mkpts1_c": mkpts1_c, "mkpts0_f": mkpts0_c, "mkpts1_f": mkpts1_c,
                   "idx_l": empty, "idx_r": empty.clone()}
            if return_matrices:
                out.update(conf_matrix_f=win0.new_zeros(0, ww, ww), sim_matrix_ff=win0.new_zeros(0, ww, (w + 2) ** 2))
            return out
        if return_matrices:
            sims = self.similarities(win0, win1)
            conf_f, sim_ff = sims["conf_matrix_f"], sims["sim_matrix_ff"]
            idx = conf_f.reshape(m, -1).argmax(dim=-1)
        else:
            idx, sim_ff = self._stage1_blocks(win0, win1, with_ff=self.cfg.subpixel != "softargmax")
        idx_l, idx_r = torch.div(idx, ww, rounding_mode="floor"), idx % ww
        offsets = _pixel_offsets(w, win0.device)
        stage1_0 = mkpts0_c + offsets[idx_l] * scale0
        stage1_1 = mkpts1_c + offsets[idx_r] * scale1
        if self.cfg.subpixel == "softargmax":
            mkpts1_f = stage1_1 + self.softargmax_offsets(win0, win1, idx_l, idx_r) * scale1
        else:
            expectation = self.local_expectation(sim_ff, idx_l if return_matrices else torch.zeros_like(idx_l), idx_r)
            mkpts1_f = stage1_1 + expectation * (3 // 2) * scale1
        out = {"mkpts0_c": stage1_0, "mkpts1_c": stage1_1, "mkpts0_f": stage1_0, "mkpts1_f": mkpts1_f,
               "idx_l": idx_l[:, None], "idx_r": idx_r[:, None]}
        if return_matrices:
            out.update(conf_matrix_f=conf_f, sim_matrix_ff=sim_ff)
        return out

"""Structure of the model: layer allocation, state_dict names and counts, quirks, size rules."""

from __future__ import annotations

import pytest
import torch

from vmatcher_hloc.config import VMatcherConfig, allocate_layers, get_config
from vmatcher_hloc.model import VMatcher
from vmatcher_hloc.model.attention import RotaryEmbedding
from vmatcher_hloc.model.blocks import column_to_row_major, row_to_column_major
from vmatcher_hloc.model.coarse import CoarseMatching
from vmatcher_hloc.model.fine import FineMatching, gather_windows

SHORT = {"mamba_v": "mv", "mamba_v_s": "mv_s"}
# the layer allocation of the reference (allocate_auto)
PATTERN_B = ("mv mlp mv_s mlp self mv mlp mv_s mlp cross mv mlp mv_s mlp self mv mlp mv_s mlp cross "
             "mv mlp mv_s mlp").split()


def test_layer_patterns_match_spec() -> None:
    assert [SHORT.get(k, k) for k in allocate_layers(24)] == PATTERN_B
    assert [SHORT.get(k, k) for k in allocate_layers(14)] == PATTERN_B[:14]
    assert get_config("vmatcher-t").mamba.layer_pattern == allocate_layers(14)


def test_layer_pattern_follows_overrides() -> None:
    cfg = get_config("vmatcher-b", cross_only=True, switch=False)
    pattern = cfg.mamba.layer_pattern
    assert pattern.count("cross") == 4 and "self" not in pattern and "mamba_v_s" not in pattern


@pytest.mark.parametrize("name,entries,params", [
    ("vmatcher-b", 224, 9_545_472), ("vmatcher-t", 166, 6_876_416),
    ("vmatcher-b-bi", 294, 9_658_112), ("vmatcher-t-bi", 208, 6_944_000)])
def test_state_dict_counts(name: str, entries: int, params: int) -> None:
    net = VMatcher(get_config(name))
    state = net.state_dict()
    assert len(state) == entries
    assert sum(p.numel() for p in net.parameters()) == params
    assert not any("rotary" in k or "inv_freq" in k for k in state)  # RoPE buffers are non-persistent
    assert "vim_layers.0.model.conv1d_x.weight" in state and "vim_layers.0.model.conv1d_x.bias" not in state
    assert state["vim_layers.4.model.in_proj.weight"].shape == (768, 256)


def test_config_overrides_by_name() -> None:
    cfg = get_config("vmatcher-t", opt=True, thr=0.0, border_rm=0)
    assert (cfg.coarse.thr, cfg.coarse.border_rm, cfg.coarse.skip_softmax) == (0.0, 0, True)
    assert VMatcherConfig().coarse.thr == 0.1  # presets do not mutate defaults
    with pytest.raises(ValueError, match="unknown VMatcher config field 'thrs'"):
        get_config("vmatcher-t", thrs=0.2)
    with pytest.raises(ValueError, match="unknown VMatcher variant"):
        get_config("vmatcher-x")


def test_column_major_roundtrip() -> None:
    tokens = torch.arange(2 * 3 * 5).float().view(1, 15, 2)
    col = row_to_column_major(tokens, (3, 5))
    assert col[0, 1, 0] == tokens[0, 5, 0]  # second column-major token = row 1, col 0
    assert torch.equal(column_to_row_major(col, (3, 5)), tokens)


def test_rotary_rotate_half() -> None:
    rope = RotaryEmbedding(32)
    x = torch.randn(1, 7, 2, 32)
    y = rope(x)
    p, j = 5, 3
    theta = p * 10000 ** (-2 * j / 32)
    expected = x[0, p, 0, j] * torch.cos(torch.tensor(theta)) - x[0, p, 0, j + 16] * torch.sin(torch.tensor(theta))
    assert torch.allclose(y[0, p, 0, j], expected, atol=1e-5)
    assert torch.allclose(y[:, 0], x[:, 0])  # position 0 is unrotated
    assert torch.allclose(y.norm(dim=-1), x.norm(dim=-1), atol=1e-4)


def _mixer_reference(mixer, u: torch.Tensor, bias_times: int) -> torch.Tensor:
    """The reference quirk written out: dt = dt_proj(dt_low) (bias included), the scan adds delta_bias = b again."""
    import torch.nn.functional as F
    from vmatcher_hloc.model.scan import selective_scan_ref

    xz = mixer.in_proj(u).transpose(1, 2)
    x, z = xz.chunk(2, dim=1)
    x = F.silu(F.conv1d(x, mixer.conv1d_x.weight, padding=1, groups=128))
    z = F.silu(F.conv1d(z, mixer.conv1d_z.weight, padding=1, groups=128))
    dt_low, B, C = mixer.x_proj(x.transpose(1, 2)).split([16, 16, 16], dim=-1)
    dt = mixer.dt_proj(dt_low).transpose(1, 2)
    bias = mixer.dt_proj.bias if bias_times == 2 else torch.zeros_like(mixer.dt_proj.bias)
    y = selective_scan_ref(x, dt, -torch.exp(mixer.A_log), B.transpose(1, 2), C.transpose(1, 2), mixer.D,
                           delta_bias=bias, delta_softplus=True)
    return mixer.out_proj(torch.cat([y, z], dim=1).transpose(1, 2))


def test_mixer_follows_spec_with_double_dt_bias() -> None:
    """Δ = softplus(W·dt_low + 2·b_dt) (bias added twice, quirk) and [y; SiLU(conv(z))] concatenated."""
    torch.manual_seed(0)
    mixer = VMatcher(get_config("vmatcher-t")).vim_layers[0].model.eval()
    u = torch.randn(1, 40, 256)
    with torch.no_grad():
        ours = mixer.forward_single(u)
        twice, once = _mixer_reference(mixer, u, 2), _mixer_reference(mixer, u, 1)
    torch.testing.assert_close(ours, twice, atol=1e-5, rtol=1e-4)
    assert (ours - once).abs().max() > 50 * (ours - twice).abs().max() + 1e-5  # the quirk is visible


def test_gather_windows_equals_unfold() -> None:
    fmap = torch.randn(2, 4, 32, 40)
    b = torch.tensor([0, 1, 1, 0])
    cells = torch.tensor([0, 5, 19, 7])  # 4 x 5 coarse grid
    for size, pad in ((8, 0), (10, 1)):
        unfolded = torch.nn.functional.unfold(fmap, size, stride=8, padding=pad)  # (B, C*size*size, L)
        unfolded = unfolded.view(2, 4, size * size, -1).permute(0, 3, 2, 1)  # (B, L, ww, C)
        torch.testing.assert_close(gather_windows(fmap, b, cells, 5, size, 8, pad), unfolded[b, cells])


def test_coarse_selection_mutual_nn_and_border() -> None:
    cm = CoarseMatching(get_config("vmatcher-t", border_rm=1, thr=0.0).coarse)
    conf = torch.full((1, 16, 16), 0.01)  # 4 x 4 grids, flat background: no other mutual maxima...
    conf[0, :, [0, 3, 12, 15]] = 0.02  # ...except in image-1 border columns, which border removal drops
    conf[0, 5, 6] = 0.9  # interior, mutual
    conf[0, 10, 9] = 0.8  # interior, mutual
    conf[0, 0, 5] = 0.95  # image-0 border cell: removed
    conf[0, 6, 6] = 0.5  # not mutual (column 6 prefers row 5)
    out = cm.select(conf, (4, 4), (4, 4))
    assert out["i_ids"].tolist() == [5, 10] and out["j_ids"].tolist() == [6, 9]
    assert torch.allclose(out["mconf"], torch.tensor([0.9, 0.8]))


def test_fine_stage2_window_wraps_negative_index() -> None:
    """Stage 2 indexes the 10x10 grid with central-crop indices: r=0 -> row -1 wraps to row 9 (quirk)."""
    fm = FineMatching(get_config("vmatcher-t").fine)
    sim = torch.full((1, 64, 100), -100.0)
    grid = sim.view(1, 64, 10, 10)
    grid[0, 3, 9, 1] = 100.0  # row -1 (wrapped), col 0 + 1 -> offset (dx=+1, dy=-1)
    e = fm.local_expectation(sim, torch.tensor([3]), torch.tensor([0]))
    torch.testing.assert_close(e, torch.tensor([[1.0, -1.0]]), atol=1e-4, rtol=0)


@pytest.mark.parametrize("shape,message", [((1, 1, 60, 64), "multiples of 8"), ((1, 1, 24, 64), "at least 32"),
                                           ((1, 3, 64, 64), "grayscale")])
def test_size_rules(shape, message) -> None:
    net = VMatcher(get_config("vmatcher-t")).eval()
    with pytest.raises(ValueError, match=message):
        net(torch.rand(shape), torch.rand(1, 1, 64, 64))


def test_empty_matches_shapes() -> None:
    net = VMatcher(get_config("vmatcher-t", thr=1e9)).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 1, 64, 96), torch.rand(1, 1, 72, 64))
    assert out["mkpts0_f"].shape == (0, 2) and out["mkpts1_f"].shape == (0, 2) and out["mconf"].shape == (0,)


def test_bn_fusion_is_exact_up_to_rounding() -> None:
    torch.manual_seed(0)
    net = VMatcher(get_config("vmatcher-t")).eval()
    for m in net.backbone.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_var.uniform_(0.5, 1.5)
            m.running_mean.normal_(0, 0.1)
            m.weight.data.normal_(1, 0.1)
    image = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        before = net.backbone(image)["feats_c"]
        net.fuse()
        after = net.backbone(image)["feats_c"]
    assert "backbone.block_1.layer.weight" in net.state_dict()
    torch.testing.assert_close(after, before, atol=1e-5, rtol=1e-5)


def test_output_keys_do_not_depend_on_training_mode() -> None:
    """The fine matrices come with ``return_fine_matrices=True`` only, in train and eval mode alike."""
    torch.manual_seed(0)
    net = VMatcher(get_config("vmatcher-t", thr=0.0))
    images = torch.rand(1, 1, 64, 64), torch.rand(1, 1, 64, 64)
    keys = {}
    with torch.no_grad():
        for training in (True, False):
            net.train(training)
            keys[training] = set(net(*images))
            keys[training, "fine"] = set(net(*images, return_fine_matrices=True))
    assert keys[True] == keys[False] and keys[True, "fine"] == keys[False, "fine"]
    assert keys[True, "fine"] - keys[True] == {"conf_matrix_f", "sim_matrix_ff"}

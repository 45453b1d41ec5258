"""Checkpoint reading, variant detection, strict loading with clear errors, and writing."""

from __future__ import annotations

import argparse
import functools
import os
import pathlib
import re
from pathlib import Path

import pytest
import torch
from torch import nn

from vmatcher_hloc.checkpoint import (count_parameters, detect_variant, inspect_state, load_weights,
                                      read_checkpoint, read_state_dict, save_state_dict)
from vmatcher_hloc.errors import CheckpointError

from tests.helpers import official_layout, shared_path

# state_dict entries and learned parameters of each variant (the official checkpoints')
COUNTS = {"vmatcher-b": (24, False, 224, 9_545_472), "vmatcher-t": (14, False, 166, 6_876_416),
          "vmatcher-b-bi": (24, True, 294, 9_658_112), "vmatcher-t-bi": (14, True, 208, 6_944_000)}


class FakeNet(nn.Module):
    """A module whose state_dict has exactly the given key -> shape layout (parameters and BN buffers)."""

    def __init__(self, layout: dict[str, tuple[int, ...]], seed: int = 0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        for key, shape in layout.items():
            *path, leaf = key.split(".")
            module = self
            for part in path:
                if part not in module._modules:
                    module.add_module(part, nn.Module())
                module = module._modules[part]
            if leaf == "num_batches_tracked":
                module.register_buffer(leaf, torch.tensor(7, dtype=torch.int64))
            elif leaf.startswith("running_"):
                module.register_buffer(leaf, torch.rand(shape, generator=gen) + 0.5)
            else:
                module.register_parameter(leaf, nn.Parameter(torch.randn(shape, generator=gen)))


def fake(variant: str, seed: int = 0) -> FakeNet:
    layers, bi, _, _ = COUNTS[variant]
    return FakeNet(official_layout(layers, bi), seed)


def lightning_file(path: Path, state: dict, dtype=torch.float16, **extra) -> Path:
    """An official-style Lightning checkpoint: 'matcher.' keys, floats stored as ``dtype``."""
    sd = {"matcher." + k: (v.to(dtype) if v.is_floating_point() else v) for k, v in state.items()}
    torch.save({"state_dict": sd, **extra}, path)
    return path


# --------------------------------------------------------------------------------------------- layout


@pytest.mark.parametrize("variant", list(COUNTS))
def test_layout_counts_match_spec(variant):
    layers, bi, entries, params = COUNTS[variant]
    layout = official_layout(layers, bi)
    assert len(layout) == entries
    assert count_parameters({k: torch.empty(s) for k, s in layout.items()}) == params
    assert detect_variant({k: torch.empty(s) for k, s in layout.items()}) == variant


def test_layout_equals_appendix_a():
    """The reference key/shape table (an appendix of the specification in the shared data folder)."""
    text = shared_path("docs", "VMATCHER_SPEC.md").read_text()
    rows = re.findall(r"^(\S+) \(([\d, ]*)\) (?:float32|int64)$", text[text.index("## Appendix A"):], re.M)
    appendix = {k: tuple(int(x) for x in s.replace(" ", "").split(",") if x) for k, s in rows}
    assert len(appendix) == 224
    assert official_layout(24) == appendix
    assert list(official_layout(24)) == list(appendix)  # same order as the reference


# --------------------------------------------------------------------------------------------- reading


def test_read_lightning_strips_one_prefix_and_converts_fp16_exactly(tmp_path):
    net = fake("vmatcher-t")
    path = lightning_file(tmp_path / "t.ckpt", net.state_dict())
    state = read_state_dict(path)
    assert list(state) == list(net.state_dict())
    for key, value in net.state_dict().items():
        if value.is_floating_point():
            assert state[key].dtype == torch.float32
            assert torch.equal(state[key], value.half().float())
        else:
            assert state[key].dtype == torch.int64 and torch.equal(state[key], value)
    torch.save({"state_dict": {"matcher.matcher.x": torch.ones(2)}}, tmp_path / "double.ckpt")
    assert list(read_state_dict(tmp_path / "double.ckpt")) == ["matcher.x"]


def test_read_bare_state_dict(tmp_path):
    net = fake("vmatcher-t")
    torch.save(net.state_dict(), tmp_path / "bare.pth")
    ckpt = read_checkpoint(tmp_path / "bare.pth")
    assert ckpt.kind == "bare" and len(ckpt.state) == 166
    assert all(torch.equal(ckpt.state[k], v) for k, v in net.state_dict().items())


class HyperParams:
    """Stands for a Lightning hyper-parameter object; unpickling must not run its code."""

    def __init__(self):
        self.lr = 1e-3

    def __setstate__(self, state):  # pragma: no cover - must never be called
        raise RuntimeError("checkpoint code executed")


def test_read_full_lightning_checkpoint_with_foreign_objects(tmp_path):
    """Official files may hold optimizer states and arbitrary pickled hyper-parameter objects."""
    net = fake("vmatcher-t")
    extra = {"epoch": 29, "global_step": 1000, "pytorch-lightning_version": "2.1.0",
             "optimizer_states": [{"state": {0: {"exp_avg": torch.zeros(3)}}, "param_groups": [{"lr": 1e-3}]}],
             "hyper_parameters": {"config": HyperParams(), "ns": argparse.Namespace(a=1),
                                  "root": pathlib.Path("/data"), "fn": functools.partial(print, 1)}}
    path = lightning_file(tmp_path / "full.ckpt", net.state_dict(), **extra)
    ckpt = read_checkpoint(path)
    assert ckpt.kind == "lightning" and len(ckpt.state) == 166
    assert "hyper_parameters" in ckpt.top_level and "optimizer_states" in ckpt.top_level
    assert any(name.endswith("HyperParams") for name in ckpt.stubbed)
    assert detect_variant(ckpt.state) == "vmatcher-t"


class Exploit:
    def __reduce__(self):
        return (os.system, ("touch exploit_marker",))


def test_refuses_checkpoint_calling_the_os(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save({"state_dict": {"a": torch.ones(1)}, "hp": Exploit()}, tmp_path / "evil.ckpt")
    with pytest.raises(CheckpointError, match=r"evil\.ckpt: refusing .*system"):
        read_checkpoint(tmp_path / "evil.ckpt")
    assert not (tmp_path / "exploit_marker").exists()


def _truncated(tmp_path: Path) -> Path:
    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": {"a": torch.ones(1000)}}, good)
    data = good.read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(data[: len(data) // 2])
    return tmp_path / "cut.ckpt"


@pytest.mark.parametrize("case, pattern", [
    ("missing", r"missing\.ckpt: checkpoint file not found"),
    ("empty", r"empty\.ckpt: checkpoint file is empty"),
    ("text", r"text\.ckpt: cannot read checkpoint: not a PyTorch checkpoint"),
    ("html", r"html\.ckpt: cannot read checkpoint: it is an HTML page"),
    ("truncated", r"cut\.ckpt: cannot read checkpoint"),
    ("no_tensors", r"no_tensors\.ckpt: no tensors found \(top-level keys: epoch, step\)"),
    ("a_list", r"a_list\.ckpt: not a checkpoint: expected a dict, found list"),
    ("bad_state", r"bad_state\.ckpt: 'state_dict' is a list"),
    ("directory", r"directory: not a file"),
])
def test_read_errors_name_the_file(tmp_path, case, pattern):
    path = tmp_path / f"{case}.ckpt"
    if case == "empty":
        path.write_bytes(b"")
    elif case == "text":
        path.write_text("hello, this is not a checkpoint\n")
    elif case == "html":
        path.write_text("<!DOCTYPE html><html><title>Google Drive - Quota exceeded</title></html>")
    elif case == "truncated":
        path = _truncated(tmp_path)
    elif case == "no_tensors":
        torch.save({"epoch": 1, "step": 2}, path)
    elif case == "a_list":
        torch.save([torch.ones(1)], path)
    elif case == "bad_state":
        torch.save({"state_dict": [torch.ones(1)]}, path)
    elif case == "directory":
        path = tmp_path / "directory"
        path.mkdir()
    with pytest.raises(CheckpointError, match=pattern) as err:
        read_checkpoint(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


# --------------------------------------------------------------------------------------------- variants


@pytest.mark.parametrize("variant", list(COUNTS))
def test_detect_variant(variant):
    assert detect_variant(fake(variant).state_dict()) == variant


def test_detect_variant_rejects_other_layouts():
    resnet = {"conv1.weight": torch.empty(64, 3, 7, 7), "fc.weight": torch.empty(10, 512), "fc.bias": torch.empty(10)}
    with pytest.raises(CheckpointError, match=r"not a VMatcher checkpoint layout: no vim_layers.*conv1, fc"):
        detect_variant(resnet)
    ten = {k: torch.empty(s) for k, s in official_layout(10).items()}
    with pytest.raises(CheckpointError, match=r"10 vim_layers"):
        detect_variant(ten)
    # 14 blocks but not the preset pattern (an MLP where a Mamba block should be)
    shuffled = {k.replace("vim_layers.0.", "vim_layers.X.").replace("vim_layers.1.", "vim_layers.0.")
                .replace("vim_layers.X.", "vim_layers.1."): v
                for k, v in {k: torch.empty(s) for k, s in official_layout(14).items()}.items()}
    with pytest.raises(CheckpointError):
        detect_variant(shuffled)


def test_inspect_fused_backbone():
    state = fake("vmatcher-t").state_dict()
    for n in range(1, 10):
        p = f"backbone.block_{n}.layer."
        state[p + "weight"] = state.pop(p + "conv.weight")
        state[p + "bias"] = state.pop(p + "conv.bias")
        for name in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
            del state[p + "bn." + name]
    info = inspect_state(state)
    assert info.bn_fused and info.variant == "vmatcher-t" and info.num_layers == 14


# --------------------------------------------------------------------------------------------- loading


def test_load_weights_strict_roundtrip(tmp_path):
    src, dst = fake("vmatcher-t-bi", seed=1), fake("vmatcher-t-bi", seed=2)
    path = lightning_file(tmp_path / "tbi.ckpt", src.state_dict(), dtype=torch.float32)
    load_weights(dst, read_state_dict(path), str(path))
    assert all(torch.equal(dst.state_dict()[k], v) for k, v in src.state_dict().items())
    dst2 = fake("vmatcher-t-bi", seed=3)
    load_weights(dst2, path)  # a path works too; prefixed keys are accepted
    assert torch.equal(dst2.state_dict()["norm_f.weight"], src.state_dict()["norm_f.weight"])


def test_load_wrong_variant_lists_keys():
    with pytest.raises(CheckpointError) as err:
        load_weights(fake("vmatcher-b"), fake("vmatcher-t").state_dict(), "t.ckpt")
    msg = str(err.value)
    assert msg.startswith("t.ckpt: checkpoint does not fit the model")
    assert ("checkpoint is vmatcher-t (14 layers) but the model is vmatcher-b (24 layers) (load it with "
            "variant='T'") in msg
    assert "58 missing keys: vim_layers.14.model.in_proj.weight, vim_layers.14.model.out_proj.weight," in msg
    assert "... (+53)" in msg and "unexpected" not in msg and "\n" not in msg

    with pytest.raises(CheckpointError) as err:
        load_weights(fake("vmatcher-t"), fake("vmatcher-b").state_dict(), "b.ckpt")
    msg = str(err.value)
    assert "checkpoint is vmatcher-b (24 layers) but the model is vmatcher-t (14 layers)" in msg
    assert "58 unexpected keys: vim_layers.14." in msg and "missing" not in msg

    with pytest.raises(CheckpointError) as err:
        load_weights(fake("vmatcher-t"), fake("vmatcher-t-bi").state_dict(), "tbi.ckpt")
    msg = str(err.value)
    assert "vmatcher-t-bi (14 layers, bidirectional) but the model is vmatcher-t (14 layers)" in msg
    assert "42 unexpected keys: vim_layers.0.model.A_log_b, vim_layers.0.model.D_b" in msg


def test_load_shape_mismatch_and_foreign_keys():
    state = fake("vmatcher-t").state_dict()
    state["norm_f.weight"] = torch.ones(128)
    state["loss.weight"] = torch.ones(1)
    del state["norm_i.weight"]
    with pytest.raises(CheckpointError) as err:
        load_weights(fake("vmatcher-t"), state, "x.ckpt")
    msg = str(err.value)
    assert "1 missing keys: norm_i.weight" in msg
    assert "1 unexpected keys: loss.weight" in msg
    assert "1 keys with another shape (checkpoint vs model): norm_f.weight (128,) vs (256,)" in msg
    assert "layers" not in msg  # same variant: no variant sentence


def test_load_fused_checkpoint_hint():
    state = fake("vmatcher-t").state_dict()
    for n in range(1, 10):
        p = f"backbone.block_{n}.layer."
        state[p + "weight"] = state.pop(p + "conv.weight")
        state[p + "bias"] = state.pop(p + "conv.bias")
        for name in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
            del state[p + "bn." + name]
    with pytest.raises(CheckpointError, match=r"checkpoint was saved after BN fusion.*63 missing keys.*"
                                              r"18 unexpected keys: backbone.block_1.layer.weight"):
        load_weights(fake("vmatcher-t"), state, "fused.ckpt")
    with pytest.raises(CheckpointError, match=r"the model's backbone is already BN-fused"):
        load_weights(FakeNet({k: tuple(v.shape) for k, v in state.items()}), fake("vmatcher-t").state_dict(), "u")


# --------------------------------------------------------------------------------------------- writing


def test_save_state_dict_official_format(tmp_path):
    net = fake("vmatcher-t")
    path = save_state_dict(net, tmp_path / "sub" / "w.pt", meta={"trained_on": "homography", "steps": 5},
                           dtype=torch.float16)
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"state_dict", "meta"}
    assert all(k.startswith("matcher.") for k in raw["state_dict"]) and len(raw["state_dict"]) == 166
    assert raw["state_dict"]["matcher.norm_f.weight"].dtype == torch.float16
    assert raw["state_dict"]["matcher.backbone.block_1.layer.bn.num_batches_tracked"].dtype == torch.int64
    # what the reference loader does: strip one 'matcher.' and load strict
    ref = fake("vmatcher-t", seed=9)
    ref.load_state_dict({k.removeprefix("matcher."): v for k, v in raw["state_dict"].items()}, strict=True)
    assert torch.equal(ref.state_dict()["norm_f.weight"], net.state_dict()["norm_f.weight"].half().float())
    ckpt = read_checkpoint(path)
    assert ckpt.kind == "vmatcher-hloc"
    assert ckpt.meta == {"trained_on": "homography", "steps": 5, "format": "vmatcher-hloc/1",
                         "variant": "vmatcher-t"}
    assert not list(path.parent.glob("*.tmp"))

    keep = read_state_dict(save_state_dict(net.state_dict(), tmp_path / "fp32.pt"))  # dtype None: float32
    assert all(torch.equal(keep[k], v) for k, v in net.state_dict().items())


def test_save_refuses_bad_input(tmp_path):
    with pytest.raises(CheckpointError, match="JSON"):
        save_state_dict(fake("vmatcher-t"), tmp_path / "a.pt", meta={"x": object()})
    fused = {"backbone.block_1.layer.weight": torch.ones(64, 1, 3, 3), "norm_f.weight": torch.ones(256)}
    with pytest.raises(CheckpointError, match="BN-fused"):
        save_state_dict(fused, tmp_path / "b.pt")
    assert not (tmp_path / "a.pt").exists() and not (tmp_path / "b.pt").exists()


# --------------------------------------------------------------------------------------------- fixtures


FIXTURES = {"T": ("vmatcher-t", 166), "TBi": ("vmatcher-t-bi", 208), "B": ("vmatcher-b", 224)}


@pytest.mark.parametrize("tag", list(FIXTURES))
def test_parity_fixture_layout(tag):
    path = shared_path("fixtures", "parity", f"vmatcher_{tag}_random.ckpt")
    variant, entries = FIXTURES[tag]
    ckpt = read_checkpoint(path)
    assert ckpt.kind == "lightning" and ckpt.top_level == ["state_dict"]
    assert len(ckpt.state) == entries and detect_variant(ckpt.state) == variant
    assert ckpt.dtypes == {"float16": entries - 11, "int64": 11}
    assert count_parameters(ckpt.state) == COUNTS[variant][3]
    assert {k: tuple(v.shape) for k, v in ckpt.state.items()} == official_layout(*COUNTS[variant][:2])


def _vmatcher():
    try:
        from vmatcher_hloc.config import get_config
        from vmatcher_hloc.model.matcher import VMatcher
    except ImportError as err:
        pytest.skip(f"model not importable: {err}")
    return VMatcher, get_config


@pytest.mark.parametrize("tag", list(FIXTURES))
def test_parity_fixture_loads_strict_into_vmatcher(tag):
    path = shared_path("fixtures", "parity", f"vmatcher_{tag}_random.ckpt")
    VMatcher, get_config = _vmatcher()
    state = read_state_dict(path)
    net = VMatcher(get_config(detect_variant(state)))
    load_weights(net, state, str(path))
    own = net.state_dict()
    assert len(own) == FIXTURES[tag][1]
    assert all(torch.equal(own[k], v) for k, v in state.items())


def test_wrong_variant_into_vmatcher_lists_keys():
    path = shared_path("fixtures", "parity", "vmatcher_B_random.ckpt")
    VMatcher, get_config = _vmatcher()
    with pytest.raises(CheckpointError) as err:
        load_weights(VMatcher(get_config("vmatcher-t")), read_state_dict(path), str(path))
    msg = str(err.value)
    assert f"{path}: checkpoint does not fit the model" in msg
    assert "checkpoint is vmatcher-b (24 layers) but the model is vmatcher-t (14 layers)" in msg
    assert "58 unexpected keys: vim_layers.14.model.in_proj.weight" in msg


def test_vmatcher_state_matches_official_layout():
    VMatcher, get_config = _vmatcher()
    for variant, (layers, bi, entries, params) in COUNTS.items():
        own = VMatcher(get_config(variant)).state_dict()
        assert {k: tuple(v.shape) for k, v in own.items()} == official_layout(layers, bi)
        assert count_parameters(own) == params

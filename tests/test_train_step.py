"""Datasets, a few optimisation steps, trainer checkpoint/resume and weight export (tiny model, small images)."""

import csv
import json

import cv2
import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from vmatcher_hloc.config import get_config
from vmatcher_hloc.train.datasets import HomographyConfig, HomographyDataset, MegaDepthDataset
from vmatcher_hloc.train.forward import training_forward
from vmatcher_hloc.train.losses import total_loss
from vmatcher_hloc.train.supervision import coarse_supervision, fine_supervision


def _texture(h=160, w=200, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


def test_homography_dataset_pairs_are_consistent():
    ds = HomographyDataset([_texture()], HomographyConfig(size=(64, 64), photometric=False), length=4, seed=1)
    s = ds[0]
    assert s["image0"].shape == (1, 64, 64) and s["valid0"].dtype == torch.bool
    H = s["H_0to1"].double().numpy()
    ys, xs = np.mgrid[8:56:4, 8:56:4]
    p0 = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1) @ H.T
    p1 = p0[:, :2] / p0[:, 2:]
    keep = (p1 > 2).all(1) & (p1 < 61).all(1) & s["valid0"].numpy()[ys.ravel(), xs.ravel()]
    i0 = s["image0"][0].numpy()[ys.ravel(), xs.ravel()][keep]
    i1 = cv2.remap(s["image1"][0].numpy(), p1[keep, 0:1].astype(np.float32), p1[keep, 1:2].astype(np.float32),
                   cv2.INTER_LINEAR)[:, 0]
    assert keep.sum() > 20 and np.abs(i0 - i1).mean() < 0.03
    assert torch.equal(ds[0]["image1"], s["image1"])  # deterministic per (seed, epoch, index)


def _write_megadepth_scene(tmp_path):
    (tmp_path / "img").mkdir()
    (tmp_path / "depth").mkdir()
    f, size = 60.0, (96, 128)
    K = np.array([[f, 0, 64], [0, f, 48], [0, 0, 1]])
    poses = [np.eye(4), np.eye(4)]
    poses[1][0, 3] = -0.2  # world-to-camera: camera 1 sits 0.2 to the right
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"img/{k}.png"), _texture(*size, seed=k))
        with h5py.File(tmp_path / f"depth/{k}.h5", "w") as h:
            h["depth"] = np.full(size, 3.0, np.float32)
    pair_infos = np.empty(1, dtype=object)
    pair_infos[0] = ((0, 1), 0.5, None)
    np.savez(tmp_path / "scene.npz", image_paths=np.array(["img/0.png", "img/1.png"], dtype=object),
             depth_paths=np.array(["depth/0.h5", "depth/1.h5"], dtype=object), intrinsics=np.stack([K, K]),
             poses=np.stack(poses), pair_infos=pair_infos)


def test_megadepth_layout_sample(tmp_path):
    """A tiny scene in the official layout: npz + h5 depth + images; depth GT maps points correctly."""
    _write_megadepth_scene(tmp_path)
    ds = MegaDepthDataset(tmp_path, tmp_path / "scene.npz", img_resize=64, depth_pad=200)
    s = ds[0]
    assert s["image0"].shape == (1, 64, 64) and s["mask0"].shape == (8, 8)
    assert s["mask0"][:6].all() and not s["mask0"][6:].any()  # 128x96 -> 64x48, padded to 64x64
    assert torch.allclose(s["scale0"], torch.tensor([2.0, 2.0]))
    batch = default_collate([s])
    spv = coarse_supervision(batch, (8, 8), (8, 8))
    f = fine_supervision(batch, spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"], (8, 8), (8, 8))
    assert len(f["f_m_ids"]) > 50
    # original-pixel shift of -f * 0.2 / 3 = -4 px = -2 resized px
    i, j = spv["spv_i_ids"][f["f_m_ids"]], spv["spv_j_ids"][f["f_m_ids"]]
    from vmatcher_hloc.train.supervision import cell_points, fine_offsets
    p0 = cell_points(i, 8) + fine_offsets()[f["f_i_ids"]]
    p1 = cell_points(j, 8) + fine_offsets()[f["f_j_ids"]] + f["expec_f_gt"]
    assert torch.allclose(p1 - p0, torch.tensor([-2.0, 0.0]), atol=5e-3)
    assert not s["mask0"].flatten()[spv["spv_i_ids"]].logical_not().any()  # no GT in padding


def _tiny_net():
    from vmatcher_hloc.model import VMatcher

    torch.manual_seed(0)
    return VMatcher(get_config("vmatcher-t", num_layers=2)).train()


def test_a_few_steps_on_one_pair_reduce_the_loss():
    net = _tiny_net()
    ds = HomographyDataset([_texture(seed=3)], HomographyConfig(size=(48, 48), photometric=False), length=1)
    batch = default_collate([ds[0]])
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=0.1)

    def loss_now():
        torch.manual_seed(1)  # same fine-stage sampling each time
        out, spv, fspv = training_forward(net, batch)
        return total_loss(out, spv, fspv)[0]

    first = loss_now()
    for _ in range(6):
        loss = loss_now()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss_now() < 0.8 * first


def test_trainer_checkpoint_resume_and_export(tmp_path):
    from vmatcher_hloc.checkpoint import read_state_dict
    from vmatcher_hloc.train import export_weights
    from vmatcher_hloc.train.trainer import Trainer, load_config, lr_at

    for k in range(3):
        cv2.imwrite(str(tmp_path / f"im{k}.png"), _texture(seed=k))
    overrides = [f"run_dir={tmp_path / 'run'}", "model_overrides={num_layers: 2}", "max_steps=2",
                 f"data.sources=[{tmp_path}]", "data.holdout=[im2]", "data.val_pairs=2",
                 "data.homography={size: [48, 48]}", "optim.batch_size=1", "optim.accumulation=1",
                 "val_every_steps=2", "log_every_steps=1", "precision=fp32"]
    t = Trainer(load_config(None, overrides))
    t.run()
    split = json.loads((tmp_path / "run/split.json").read_text())
    assert split["val"] == [str(tmp_path / "im2.png")] and len(split["train"]) == 2
    ckpt = torch.load(tmp_path / "run/last.ckpt", weights_only=False)
    assert ckpt["global_step"] == 2 and all(k.startswith("matcher.") for k in ckpt["state_dict"])
    assert ckpt["optimizer_states"][0]["state"]
    assert (tmp_path / "run/val_log.jsonl").read_text().count("auc@5") == 1
    t2 = Trainer(load_config(None, overrides))
    t2.resume(tmp_path / "run/last.ckpt")
    assert t2.step == 2 and t2.samples == 2 and t2.optimizer_steps == 2  # the optimizer state came along
    t2.run()
    assert torch.load(tmp_path / "run/last.ckpt", weights_only=False)["global_step"] == 4
    out = export_weights(tmp_path / "run/last.ckpt", tmp_path / "w.pt")
    raw = torch.load(out, weights_only=True)
    assert raw["meta"]["global_step"] == 4
    assert all(v.dtype == torch.float16 for v in raw["state_dict"].values() if v.is_floating_point())
    state = read_state_dict(out)
    net = _tiny_net()
    net.load_state_dict(state, strict=True)
    t3 = Trainer(load_config(None, overrides + ["optim.warmup_steps=3"]))
    t3.resume(out)  # exported weights resume too (fresh optimizer)
    assert t3.step == 4 and t3.samples == 4 and t3.optimizer_steps == 0
    t3.run()  # and warm the lr up again from where the run stood (past the schedule's own warm-up)
    rows = list(csv.DictReader(open(tmp_path / "run/train_log.csv")))
    o = t3.cfg.optim
    assert [float(r["lr"]) for r in rows[-2:]] == pytest.approx([0.1 * lr_at(4, o), 0.4 * lr_at(5, o)], rel=1e-4)


def test_trainer_with_the_softargmax_loss_logs_it_and_exports_the_mode(tmp_path):

    from vmatcher_hloc.train import export_weights
    from vmatcher_hloc.train.trainer import Trainer, load_config

    for k in range(3):
        cv2.imwrite(str(tmp_path / f"im{k}.png"), _texture(seed=k))
    overrides = [f"run_dir={tmp_path / 'run'}", "model_overrides={num_layers: 2, subpixel: softargmax}",
                 "loss.subpixel_weight=1.0", "max_steps=2", f"data.sources=[{tmp_path}]", "data.holdout=[im2]",
                 "data.val_pairs=0", "data.homography={size: [48, 48]}", "optim.batch_size=1",
                 "optim.accumulation=1", "log_every_steps=1", "precision=fp32"]
    t = Trainer(load_config(None, overrides))
    assert t.net.config.fine.subpixel == "softargmax"
    t.run()
    rows = list(csv.DictReader(open(tmp_path / "run/train_log.csv")))
    assert len(rows) == 2 and all(float(r["loss_s"]) > 0 for r in rows)
    loss = float(rows[0]["loss"])
    parts = sum(float(rows[0][k]) * w for k, w in (("loss_c", 1), ("loss_f", 1), ("loss_l", 0.25), ("loss_s", 1)))
    assert abs(loss - parts) < 1e-3
    out = export_weights(tmp_path / "run/last.ckpt", tmp_path / "w.pt")
    assert torch.load(out, weights_only=True)["meta"]["subpixel"] == "softargmax"


def test_trainer_freeze_trains_only_the_unfrozen_modules(tmp_path):
    from vmatcher_hloc.train.trainer import Trainer, TrainConfigError, load_config

    for k in range(3):
        cv2.imwrite(str(tmp_path / f"im{k}.png"), _texture(seed=k))
    frozen = ["backbone", "vim_layers", "norm_i", "norm_f"]
    overrides = [f"run_dir={tmp_path / 'run'}", "model_overrides={num_layers: 2}", "max_steps=2",
                 f"data.sources=[{tmp_path}]", "data.holdout=[im2]", "data.val_pairs=1",
                 "data.homography={size: [48, 48]}", "optim.batch_size=1", "optim.accumulation=1",
                 "val_every_steps=1", "log_every_steps=1", "precision=fp32", f"freeze=[{', '.join(frozen)}]"]
    t = Trainer(load_config(None, overrides))
    before = {k: v.clone() for k, v in t.net.state_dict().items()}
    t.run()  # validation runs between the steps: the frozen modules must come back in eval mode
    after = t.net.state_dict()
    changed = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"fine_preprocess"}  # weights and batch-norm statistics of the rest untouched
    assert not any(m.training for name in frozen for m in getattr(t.net, name).modules())
    assert t.net.fine_preprocess.training
    with pytest.raises(TrainConfigError, match="backbon"):
        Trainer(load_config(None, overrides[:-1] + ["freeze=[backbon]"]))


def test_trainer_runs_on_megadepth_layout(tmp_path):
    from vmatcher_hloc.train.trainer import Trainer, load_config

    _write_megadepth_scene(tmp_path)
    overrides = [f"run_dir={tmp_path / 'run'}", "model_overrides={num_layers: 2}", "max_steps=1",
                 "data.kind=megadepth", "data.sources=[]", "log_every_steps=1", "precision=fp32",
                 f"data.megadepth={{root: {tmp_path}, npz: [{tmp_path / 'scene.npz'}], img_resize: 64, depth_pad: 200}}",
                 "optim.batch_size=1", "optim.accumulation=1", "val_every_steps=0"]
    t = Trainer(load_config(None, overrides))
    t.run()
    row = (tmp_path / "run/train_log.csv").read_text().splitlines()[1].split(",")
    assert t.step == 1 and float(row[4]) > 0  # a finite, positive loss was logged


def test_shipped_configs_parse_and_lr_schedule():
    from pathlib import Path

    from vmatcher_hloc.train.trainer import TrainConfigError, load_config, lr_at

    root = Path(__file__).resolve().parents[1]
    cfg = load_config(root / "configs/train_homography_t.yaml")
    assert cfg.model == "vmatcher-t" and cfg.data.homography["size"] == [256, 256]
    assert load_config(root / "configs/train_megadepth_t.yaml").data.kind == "megadepth"
    kinds = {path.name: load_config(path).data.kind for path in sorted((root / "configs").glob("*.yaml"))}
    assert kinds["train_mixed_t.yaml"] == "mixed" and kinds["finetune_zoom_t.yaml"] == "homography", kinds
    o = cfg.optim
    assert lr_at(0, o) == pytest.approx(o.lr * o.warmup_ratio)
    assert lr_at(o.warmup_steps, o) == pytest.approx(o.lr)
    assert lr_at(o.total_steps, o) == pytest.approx(o.lr * o.min_lr_ratio)
    # a fresh optimizer at step 5000 (resumed from exported weights) warms up again, then rejoins the cosine
    assert lr_at(5000, o, optimizer_steps=0) == pytest.approx(lr_at(5000, o) * o.warmup_ratio)
    assert lr_at(5000, o, optimizer_steps=o.warmup_steps // 2) == pytest.approx(
        lr_at(5000, o) * (1 + o.warmup_ratio) / 2)
    assert lr_at(5000, o, optimizer_steps=o.warmup_steps) == lr_at(5000, o) < o.lr
    with pytest.raises(TrainConfigError, match="unknown key"):
        load_config(None, ["optim.lrr=1"])


def test_trainer_resolves_auto_precision_by_cpu(monkeypatch, tmp_path):
    """precision 'auto': fp32 where bf16 would be emulated, bf16 with AMX; fp16 on the CPU is a named error."""
    from vmatcher_hloc.train.trainer import Trainer, TrainConfigError, load_config

    for k in range(2):
        cv2.imwrite(str(tmp_path / f"im{k}.png"), _texture(seed=k))
    overrides = [f"run_dir={tmp_path / 'run'}", "model_overrides={num_layers: 2}", f"data.sources=[{tmp_path}]",
                 "data.holdout=[im1]", "data.val_pairs=1", "data.homography={size: [48, 48]}"]
    assert load_config(None, overrides).precision == "auto"
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert Trainer(load_config(None, overrides)).cfg.precision == "fp32"
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert Trainer(load_config(None, overrides)).cfg.precision == "bf16"
    with pytest.raises(TrainConfigError, match="precision: precision 'fp16' needs a CUDA device"):
        Trainer(load_config(None, overrides + ["precision=fp16"]))


def test_padded_inputs_run_the_stack_on_the_valid_region(tmp_path):
    """With padding masks the stack sees only the unpadded top-left region (reference): inside it the
    features equal the stack run on the cropped backbone tokens, outside they are zero."""
    from vmatcher_hloc.model.blocks import run_blocks
    from vmatcher_hloc.model.common import map_to_tokens
    from vmatcher_hloc.train.forward import valid_region

    _write_megadepth_scene(tmp_path)
    batch = default_collate([MegaDepthDataset(tmp_path, tmp_path / "scene.npz", img_resize=64, depth_pad=200)[0]])
    assert valid_region(batch["mask0"], "mask0") == (6, 8) and valid_region(None, "mask0") is None
    net = _tiny_net().eval()
    with torch.no_grad():
        enc = net.encode(batch["image0"], batch["image1"], (6, 8), (6, 8))
        feats = [net.backbone(batch[k])["feats_c"][..., :6, :8] for k in ("image0", "image1")]
        x0, x1 = (net.norm_i(map_to_tokens(f)) for f in feats)
        ref0, _ = run_blocks(net.vim_layers, net.norm_f, x0, x1, (6, 8), (6, 8))
    grid = enc["feat_c0"].view(1, 8, 8, -1)
    torch.testing.assert_close(grid[:, :6].reshape(1, 48, -1), ref0)
    assert not grid[:, 6:].any() and enc["hw0_c"] == (8, 8)
    with pytest.raises(ValueError, match="within the coarse grid"):
        net.encode(batch["image0"], batch["image1"], (9, 8), None)
    two = torch.stack([batch["mask0"][0], torch.ones(8, 8, dtype=torch.bool)])
    with pytest.raises(ValueError, match="batch_size 1"):
        valid_region(two, "mask0")


def test_config_numbers_yaml_reads_as_strings_are_coerced_and_bad_ones_named() -> None:
    """YAML 1.1 reads 1e-4 (no dot) as a string: it must still set a float field; non-numbers name the key."""
    from vmatcher_hloc.train.trainer import TrainConfigError, load_config

    cfg = load_config(None, ["optim.lr=1e-4", "optim.total_steps=5e3", "optim.warmup_steps=10"])
    assert cfg.optim.lr == 1e-4 and isinstance(cfg.optim.lr, float)
    assert cfg.optim.total_steps == 5000 and isinstance(cfg.optim.total_steps, int)
    for bad, key in (("optim.lr=fast", "optim.lr"), ("optim.total_steps=2.5", "optim.total_steps")):
        with pytest.raises(TrainConfigError, match=key):
            load_config(None, [bad])


def test_average_weights_is_the_mean_and_refuses_mixed_files(tmp_path):
    from vmatcher_hloc import cli
    from vmatcher_hloc.checkpoint import read_checkpoint, save_state_dict
    from vmatcher_hloc.errors import CheckpointError
    from vmatcher_hloc.train import average_weights

    nets = [_tiny_net() for _ in range(2)]
    with torch.no_grad():
        for k, net in enumerate(nets):
            for p in net.parameters():
                p.copy_(torch.randn(p.shape, generator=torch.Generator().manual_seed(k + p.numel())))
    files = [save_state_dict(net, tmp_path / f"w{k}.pt", meta={"subpixel": "softargmax", "global_step": 10 * k},
                             dtype=torch.float32) for k, net in enumerate(nets)]
    assert cli.main(["train", "average", str(files[0]), str(files[1]), str(tmp_path / "avg.pt"),
                     "--dtype", "float32"]) == 0
    avg = read_checkpoint(tmp_path / "avg.pt")
    a, b = (read_checkpoint(f).state for f in files)
    assert avg.meta["subpixel"] == "softargmax" and avg.meta["averaged"] == [str(f) for f in files]
    for key, value in avg.state.items():
        if value.is_floating_point():
            torch.testing.assert_close(value, (a[key].double() + b[key].double()).div(2).float(), rtol=0, atol=1e-7)
    assert any(not torch.equal(avg.state[key], a[key]) for key in a if a[key].is_floating_point())
    other = save_state_dict(nets[1], tmp_path / "ref.pt", meta={"subpixel": "reference"})
    with pytest.raises(CheckpointError, match="different sub-pixel modes"):
        average_weights([files[0], other], tmp_path / "bad.pt")
    from vmatcher_hloc.model import VMatcher

    one_layer = save_state_dict(VMatcher(get_config("vmatcher-t", num_layers=1)), tmp_path / "one.pt",
                                meta={"subpixel": "softargmax"})
    with pytest.raises(CheckpointError, match="keys differ"):
        average_weights([files[0], one_layer], tmp_path / "bad.pt")
    assert cli.main(["train", "average", str(files[0]), str(tmp_path / "x.pt")]) == 2

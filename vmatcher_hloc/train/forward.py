"""Training forward pass composed from the model's stages (``VMatcher.encode``, coarse similarity and
selection, ``fine_windows``, fine similarities), with the reference's training-time coarse sampling:
predicted matches topped up with random ground-truth matches, as the reference trains, so the fine stages
always train.
"""

from __future__ import annotations

import torch

from .supervision import coarse_supervision, fine_supervision


def masked_similarity(net: torch.nn.Module, feat0: torch.Tensor, feat1: torch.Tensor,
                      mask0: torch.Tensor | None, mask1: torch.Tensor | None) -> torch.Tensor:
    """Coarse dual-softmax; padded cells (``mask*`` False) get logits -1e9 as in the reference."""
    cm = net.coarse_matching
    if mask0 is None:
        return cm.similarity(feat0, feat1)
    cfg = cm.cfg
    f0, f1 = feat0.float() / feat0.shape[-1] ** 0.5, feat1.float() / feat1.shape[-1] ** 0.5
    with torch.autocast(feat0.device.type, enabled=False):
        sim = torch.einsum("nlc,nsc->nls", f0, f1) / cfg.dsmax_temperature
    valid = mask0.flatten(1)[:, :, None] & mask1.flatten(1)[:, None, :]
    sim = sim.masked_fill(~valid, -1e9)
    return sim.softmax(1) * sim.softmax(2)


def valid_region(mask: torch.Tensor | None, name: str) -> tuple[int, int] | None:
    """The coarse (rows, cols) of the unpadded top-left region marked by a padding mask (N, h, w), which
    the stack then runs on (reference); None without a mask. All samples of a batch must share it (the
    reference trains MegaDepth with batch size 1)."""
    if mask is None:
        return None
    rows, cols = mask.any(2).sum(1), mask.any(1).sum(1)
    if bool((rows != rows[0]).any() or (cols != cols[0]).any()):
        raise ValueError(f"{name}: the samples of this batch have different unpadded regions "
                         f"({rows.tolist()} rows, {cols.tolist()} columns); train padded data with batch_size 1")
    return int(rows[0]), int(cols[0])


def sample_fine_training_matches(pred: dict[str, torch.Tensor], spv: dict[str, torch.Tensor], n_pairs: int,
                                 num_cells: int, train_coarse_percent: float = 0.3,
                                 pad_num_gt_min: int = 200) -> dict[str, torch.Tensor]:
    """Up to ``train_coarse_percent * max(L, S)`` per pair of predicted matches, padded with random
    ground-truth matches (at least ``pad_num_gt_min``; their ``mconf`` is 0), as the reference."""
    device = pred["b_ids"].device
    num_train = max(2, int(n_pairs * num_cells * train_coarse_percent))
    pad_min = min(pad_num_gt_min, num_train // 2)
    num_pred = len(pred["b_ids"])
    if num_pred <= num_train - pad_min:
        pred_idx = torch.arange(num_pred, device=device)
    else:
        pred_idx = torch.randint(num_pred, (num_train - pad_min,), device=device)
    gt_b, gt_i, gt_j = spv["spv_b_ids"], spv["spv_i_ids"], spv["spv_j_ids"]
    if len(gt_b) == 0:  # reference: a dummy ground-truth match (0, 0, 0)
        gt_b = gt_i = gt_j = torch.zeros(1, dtype=torch.long, device=device)
    gt_idx = torch.randint(len(gt_b), (max(num_train - num_pred, pad_min),), device=device)
    return {"b_ids": torch.cat([pred["b_ids"][pred_idx], gt_b[gt_idx]]),
            "i_ids": torch.cat([pred["i_ids"][pred_idx], gt_i[gt_idx]]),
            "j_ids": torch.cat([pred["j_ids"][pred_idx], gt_j[gt_idx]]),
            "mconf": torch.cat([pred["mconf"][pred_idx], torch.zeros(len(gt_idx), device=device)])}


def training_forward(net: torch.nn.Module, batch: dict, train_coarse_percent: float | None = None,
                     pad_num_gt_min: int | None = None) -> tuple[dict, dict, dict]:
    """-> (out with ``conf_matrix``, ``conf_matrix_f``, ``sim_matrix_ff``, ``sim_matrix_f`` and the fine ids; coarse
    supervision; fine supervision)."""
    cfg = net.config.coarse
    enc = net.encode(batch["image0"], batch["image1"], *(valid_region(batch.get(k), k) for k in ("mask0", "mask1")))
    hw0_c, hw1_c = enc["hw0_c"], enc["hw1_c"]
    spv = coarse_supervision(batch, hw0_c, hw1_c)
    conf = masked_similarity(net, enc["feat_c0"], enc["feat_c1"], batch.get("mask0"), batch.get("mask1"))
    with torch.no_grad():
        pred = net.coarse_matching.select(conf.detach(), hw0_c, hw1_c)
    n = batch["image0"].shape[0]
    ids = sample_fine_training_matches(
        pred, spv, n, max(hw0_c[0] * hw0_c[1], hw1_c[0] * hw1_c[1]),
        cfg.train_coarse_percent if train_coarse_percent is None else train_coarse_percent,
        cfg.train_pad_num_gt_min if pad_num_gt_min is None else pad_num_gt_min)
    win0, win1 = net.fine_windows(enc, ids["b_ids"], ids["i_ids"], ids["j_ids"])
    sims = net.fine_matching.similarities(win0, win1)
    fspv = fine_supervision(batch, ids["b_ids"], ids["i_ids"], ids["j_ids"], hw0_c, hw1_c)
    out = {"conf_matrix": conf, **sims, "num_pred": len(pred["b_ids"]), "hw0_c": hw0_c, "hw1_c": hw1_c, **ids}
    return out, spv, fspv


def _float(x):
    if torch.is_tensor(x):
        return x.float() if x.is_floating_point() else x
    if isinstance(x, tuple):
        return tuple(_float(v) for v in x)
    return x


def convs_in_fp32(net: torch.nn.Module) -> None:
    """Run the convolutional parts (backbone, fine preprocess) outside autocast.

    An option for CPUs where oneDNN's bf16 convolution backward is slow. On AMX CPUs bf16 convolutions
    train faster than fp32 ones, so the shipped config leaves them under autocast. Idempotent.
    """
    for module in (net.backbone, net.fine_preprocess):
        if getattr(module, "_convs_fp32", False):
            continue
        forward = module.forward

        def wrapped(*args, _forward=forward, **kwargs):
            device = next(iter(net.parameters())).device.type
            with torch.autocast(device, enabled=False):
                return _forward(*_float(args), **{k: _float(v) for k, v in kwargs.items()})

        module.forward = wrapped
        module._convs_fp32 = True

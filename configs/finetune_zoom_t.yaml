# Fine-tune the shipped VMatcher-T towards larger zoom: each view zoomed within [0.63, 1.58], so pairs up to
# 2.5x apart (the acceptance check in docs/MODEL_CARD.md), rotations as in training. Whole network.
# Relative paths are resolved against the repository root. Run (a fresh optimizer warms the lr up again):
#   vmatcher-hloc train --config configs/finetune_zoom_t.yaml --data PHOTOS \
#       --resume vmatcher_hloc/weights/vmatcher-t_homography.pt
# and continue with --resume runs/finetune_zoom_t/last.ckpt.
model: vmatcher-t
model_overrides: {subpixel: softargmax}  # the shipped file's sub-pixel mode
run_dir: runs/finetune_zoom_t
seed: 67
threads: 2
precision: auto
channels_last: true
convs_fp32: false
data:
  kind: homography
  sources: [data, "skimage:all"]
  holdout: [st_pauls_cathedral, united_states_capitol, cour_carree_markers, seq-04, "skimage:coffee",
            "skimage:chelsea", "skimage:astronaut"]
  exclude: [depth_posed]
  max_side: 1024
  homography:
    size: [256, 256]
    max_angle: 25.0
    scale_range: [0.63, 1.58]
    perspective: 0.1
    translation: 0.08
    crop_fraction: [0.35, 0.9]
  val_homography:  # the distribution of the acceptance check (its photos, other warps): picks best.ckpt
    photometric: true
    max_angle: 22.5
    scale_range: [0.632, 1.58]
  val_pairs: 48
  val_seed: 12345
optim:
  lr: 1.0e-4          # the last whole-network lr of the shipped recipe
  weight_decay: 0.1
  warmup_steps: 100   # counted from the resume when the optimizer is fresh
  warmup_ratio: 0.1
  total_steps: 30000
  min_lr_ratio: 0.05
  batch_size: 2
  accumulation: 2
  grad_clip: 0.0
checkpoint_minutes: 10
val_every_steps: 0
val_every_minutes: 30
log_every_steps: 10

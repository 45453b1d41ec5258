# VMatcher-T from scratch on random homographies of real photos (CPU, bf16 autocast where it is native).
# Relative paths are resolved against the repository root (the parent of this folder). Run:
#   vmatcher-hloc train --config configs/train_homography_t.yaml --data PHOTOS
# PHOTOS is the photo folder (default: data/ in the repository root; docs/MODEL_CARD.md lists what the
# shipped weights were trained on). Resume (weights, optimizer state, sample counter):
#   vmatcher-hloc train --config configs/train_homography_t.yaml --data PHOTOS --resume runs/train_t/last.ckpt
model: vmatcher-t
run_dir: runs/train_t  # --run-dir DIR overrides
seed: 66
threads: 2
precision: auto      # bf16 on a CPU with AVX512-BF16/AMX, else fp32 (emulated bf16 trains far slower)
channels_last: true
convs_fp32: false     # convs under bf16 autocast too (faster than fp32 convs on AMX); true keeps them fp32
data:
  kind: homography
  sources: [data, "skimage:all"]  # photo folders (--data DIR replaces them) and scikit-image's photos
  # whole scenes held out for validation (different images, not just different warps)
  holdout: [st_pauls_cathedral, united_states_capitol, cour_carree_markers, seq-04, "skimage:coffee",
            "skimage:chelsea", "skimage:astronaut"]
  exclude: []
  max_side: 1024
  homography:
    size: [256, 256]
    max_angle: 25.0
    scale_range: [0.8, 1.25]
    perspective: 0.1
    translation: 0.08
    crop_fraction: [0.35, 0.9]
  val_homography:
    photometric: true
  val_pairs: 48
  val_seed: 12345
optim:
  lr: 4.0e-4          # reference linear scaling: 6.4e-3 * (batch * accumulation) / 64
  weight_decay: 0.1
  warmup_steps: 200
  warmup_ratio: 0.1
  total_steps: 30000
  min_lr_ratio: 0.05
  batch_size: 2
  accumulation: 2
  grad_clip: 0.0
checkpoint_minutes: 10
val_every_steps: 0
val_every_minutes: 20
log_every_steps: 10

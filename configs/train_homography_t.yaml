# VMatcher-T from scratch on random homographies of real photos (CPU, bf16 autocast).
# Paths are relative to the repository root. Run:
#   vmatcher-hloc train --config configs/train_homography_t.yaml
# Resume (weights, optimizer state, sample counter):
#   vmatcher-hloc train --config configs/train_homography_t.yaml --resume /work/runs/train_t/last.ckpt
model: vmatcher-t
run_dir: /work/runs/train_t
seed: 66
threads: 2
precision: auto      # bf16 on a CPU with AVX512-BF16/AMX (a 2.8x slower step where emulated), else fp32
channels_last: true
convs_fp32: false     # bf16 convs too: fwd+bwd 3-5x faster than fp32 on AMX (micro-step 3.1 -> 2.2 s); true keeps them fp32
data:
  kind: homography
  sources: [../shared/data, "skimage:all"]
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

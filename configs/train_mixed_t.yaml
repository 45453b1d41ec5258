# Fine-tune the shipped VMatcher-T on 3-D parallax: depth pairs (real RGB-D sequences and synthetic scenes in
# the MegaDepth layout written by tools/make_training_scenes.py) mixed with homography pairs whose rotations
# reach further than the shipped recipe's (per view ±35 deg, so relative rotations up to 70 deg; zoom as in
# finetune_zoom_t.yaml). Whole network, the shipped file's sub-pixel mode and loss. Relative paths are resolved
# against the repository root. Run (a fresh optimizer warms the lr up again):
#   python tools/make_training_scenes.py --out runs/scenes --depth-posed DATA/depth_posed \
#       --exclude 7scenes_redkitchen_tsdf --synthetic 24
#   vmatcher-hloc train --config configs/train_mixed_t.yaml --data PHOTOS \
#       --resume vmatcher_hloc/weights/vmatcher-t_homography.pt
# and continue with --resume runs/train_mixed_t/last.ckpt. (7-Scenes is left out: its non-commercial terms
# would pass to the weights.) Tried from the shipped weights, this lowers wide-baseline pose accuracy: see
# docs/TRAINING_EXPERIMENTS.md.
model: vmatcher-t
model_overrides: {subpixel: softargmax}  # the shipped file's sub-pixel mode
run_dir: runs/train_mixed_t
seed: 68
threads: 2
precision: auto
channels_last: true
convs_fp32: false
data:
  kind: mixed
  homography_fraction: 0.4    # share of batches that are homography pairs; the rest are depth pairs
  megadepth:
    root: runs/scenes
    npz: [runs/scenes/index]
    min_overlap_score: 0.1
    img_resize: 320           # longest side, floored to /8, zero-padded square
    depth_pad: 640            # depth maps are at most 640 px (make_training_scenes --max-side)
  sources: [data, "skimage:all"]
  holdout: [st_pauls_cathedral, united_states_capitol, cour_carree_markers, seq-04, "skimage:coffee",
            "skimage:chelsea", "skimage:astronaut"]
  exclude: [depth_posed]
  max_side: 1024
  homography:
    size: [256, 256]
    max_angle: 35.0
    scale_range: [0.63, 1.58]
    perspective: 0.1
    translation: 0.08
    crop_fraction: [0.35, 0.9]
  val_homography:  # the validation pairs of finetune_zoom_t.yaml, so figures compare
    photometric: true
    max_angle: 22.5
    scale_range: [0.632, 1.58]
  val_pairs: 48
  val_seed: 12345
loss:
  subpixel_weight: 16.0
optim:
  lr: 5.0e-5
  weight_decay: 0.1
  warmup_steps: 60            # counted from the resume when the optimizer is fresh
  warmup_ratio: 0.1
  total_steps: 30000
  min_lr_ratio: 0.05
  batch_size: 1               # depth pairs differ in aspect ratio: padded batches must share the unpadded region
  accumulation: 4
  grad_clip: 0.0
checkpoint_minutes: 10
val_every_steps: 0
val_every_minutes: 30
log_every_steps: 10

# Fine-tune VMatcher-T on real 3-D parallax from photo collections made into pseudo ground truth by pycolmap's
# SIFT SfM (depth known near the model's 3-D points, interpolated over small triangles between them), mixed
# with homography pairs. sacre_coeur (the pose check's scene) is never an SfM scene. Whole network, the
# shipped file's sub-pixel mode and loss. Relative paths resolve against the repository root:
#   python tools/make_training_scenes.py --out runs/sfm_scenes --max-side 640 \
#       --sfm "sceaux=PHOTOS/sceaux_castle/*.jpg" "maupertuis=PHOTOS/kapture_samples/maupertuis_openMVG/images/*.jpg"
#   vmatcher-hloc train --config configs/train_sfm_t.yaml --data PHOTOS --resume WEIGHTS.pt
# and continue with --resume runs/train_sfm_t/last.ckpt. (The other collections here, a few photos each, give
# SIFT no model or a few dozen points.)
# The shipped file (step 6486) came from step 5470 through two runs of this config, each followed by a
# fine-stage phase of configs/finetune_zoom_t.yaml; the second with --set data.homography_fraction=0.65
# --set data.homography.max_angle=35.0. The commands are in docs/MODEL_CARD.md ("Optimisation recipe").
model: vmatcher-t
model_overrides: {subpixel: softargmax}  # the shipped file's sub-pixel mode
run_dir: runs/train_sfm_t
seed: 71
threads: 2
precision: auto
channels_last: true
convs_fp32: false
data:
  kind: mixed
  homography_fraction: 0.5    # share of batches that are homography pairs; the rest are SfM pairs
  megadepth:
    root: runs/sfm_scenes
    npz: [runs/sfm_scenes/index]
    min_overlap_score: 0.1
    img_resize: 384           # longest side, floored to /8, zero-padded square
    depth_pad: 640            # the scenes are written at most 640 px (make_training_scenes --max-side)
    symmetric: true           # each pair in both orders
    max_angle: 0.0            # turn each pair's second view by up to this many degrees about its optical axis
  sources: [data, "skimage:all"]
  holdout: [st_pauls_cathedral, united_states_capitol, cour_carree_markers, seq-04, "skimage:coffee",
            "skimage:chelsea", "skimage:astronaut"]
  exclude: [depth_posed]
  max_side: 1024
  homography:                 # as finetune_zoom_t.yaml (the shipped file's last phases)
    size: [256, 256]
    max_angle: 25.0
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

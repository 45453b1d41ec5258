# VMatcher-T on MegaDepth (official layout: scene-info .npz + depth .h5 + images), with the upstream
# (ELoFTR / VMatcher) MegaDepth settings where this trainer has them: 832 px longest side, square zero
# padding, batch 1, accumulation 32 (T), AdamW lr 8e-4 (upstream's effective value), wd 0.1, warm-up
# from 0.1x. Upstream decays with MultiStepLR per epoch; this trainer uses a cosine decay over total_steps.
# Relative paths are resolved against the repository root (the parent of this folder); elsewhere:
#   vmatcher-hloc train --config configs/train_megadepth_t.yaml --data PHOTOS \
#       --set data.megadepth.root=MEGADEPTH --set "data.megadepth.npz=[MEGADEPTH/index/scene_info_0.1_0.7_no_sfm]"
model: vmatcher-t
run_dir: runs/train_megadepth_t
seed: 66
threads: 2
precision: auto      # bf16 on a CPU with AVX512-BF16/AMX, else fp32; fp16 on CUDA (set device: cuda)
channels_last: true
data:
  kind: megadepth
  megadepth:
    root: data/megadepth                        # contains phoenix/... images and depth_undistorted/...
    npz: [data/megadepth/index/scene_info_0.1_0.7_no_sfm]  # scene-info files, or folders of them
    min_overlap_score: 0.0
    img_resize: 832
    depth_pad: 2000
  sources: [data]                               # held-out photos for homography validation (--data DIR)
  holdout: [st_pauls_cathedral, united_states_capitol, cour_carree_markers, seq-04]
  homography: {size: [480, 480]}
  val_pairs: 48
optim:
  lr: 8.0e-4
  weight_decay: 0.1
  warmup_steps: 15000
  warmup_ratio: 0.1
  total_steps: 300000
  batch_size: 1
  accumulation: 32
checkpoint_minutes: 30
val_every_steps: 5000
log_every_steps: 50

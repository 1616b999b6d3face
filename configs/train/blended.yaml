# The paper's BlendedMVS training (the official `train.py`): 3 sources, 32/16/8 hypotheses at 4/2/1
# intervals,
# visibility fusion, stage weights 0.5/1/2, Adam lr 1e-3 halved at 62.5/75/87.5 % of 80 000 steps
# of batch 2, 768x576 resized and centre-cropped to 640x512, augmentation on.
# vismvs-train --config configs/train/blended.yaml [--resume]
model:
  stages:
    - {feature_scale: 8, depth_num: 32, interval_scale: 4}
    - {feature_scale: 4, depth_num: 16, interval_scale: 2}
    - {feature_scale: 2, depth_num: 8, interval_scale: 1}
  fusion: visibility
data:
  layout: blended
  root: ../../data/BlendedMVS
  scene_list: training_list.txt
  mode: train
  num_src: 3
  max_d: 128
  resize: {kind: fixed, width: 768, height: 576}
  crop: {width: 640, height: 512}
  augment: true
val:
  layout: blended
  root: ../../data/BlendedMVS
  scene_list: validation_list.txt
  mode: val
  num_src: 3
  max_d: 128
  resize: {kind: fixed, width: 768, height: 576}
  crop: null
  augment: false
train:
  run_dir: ../../runs/blended
  steps: 80000
  batch_size: 2
  learning_rate: 1.0e-3
  lr_milestones: [0.625, 0.75, 0.875]
  lr_factor: 0.5
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0
  stage_weights: [0.5, 1.0, 2.0]
  seed: 0
  threads: 0
  device: auto
  workers: 4
  checkpoint_every: 5000
  keep_last: 3
  validate_every: 5000
  val_samples: 200
  log_every: 100

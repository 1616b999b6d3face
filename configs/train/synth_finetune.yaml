# The second leg of the recipe behind checkpoints/vismvsnet-synth.safetensors (checkpoints/README.md):
# from the first leg's step-2000 weights (configs/train/synth.yaml, its best validation), on the
# same data, for the low-rate end of the schedule: Adam's moments restarted, a new data order
# (seed 8, so the first leg's first samples are not replayed) and the rate the first leg had
# reached (2.5e-4), halved at 40 % and 70 % of 1500 steps (600, 1050).
#   TRAIN_CONFIG=configs/train/synth_finetune.yaml bash scripts/train_synth.sh
# Data, model, loss and validation are those of configs/train/synth.yaml (below, unchanged).
model:
  stages:
    - {feature_scale: 8, depth_num: 32, interval_scale: 4}
    - {feature_scale: 4, depth_num: 16, interval_scale: 2}
    - {feature_scale: 2, depth_num: 8, interval_scale: 1}
  fusion: visibility
data:
  layout: blended
  root: data/synth_train
  scene_list: training_list.txt
  mode: train
  num_src: 5
  num_src_min: 1
  random_sources: true
  random_sources_from: 5
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: true
val:
  layout: blended
  root: data/synth_train
  scene_list: validation_list.txt
  mode: val
  num_src: 3
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
train:
  run_dir: runs/synth_finetune
  init: runs/synth_from_average/step_00002000.safetensors
  steps: 1500
  batch_size: 1
  learning_rate: 2.5e-4
  lr_milestones: [0.4, 0.7]
  lr_factor: 0.5
  stage_weights: [0.5, 1.0, 2.0]
  seed: 8
  threads: 2
  device: cpu
  workers: 1
  checkpoint_every: 50
  keep_last: 2
  validate_every: 250
  val_samples: 40
  log_every: 10

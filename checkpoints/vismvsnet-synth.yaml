# Config of checkpoints/vismvsnet-synth.safetensors: the resolved config of the run whose
# checkpoints it averages, the third leg of its recipe (configs/train/synth_leg3.yaml, run directory
# runs/synth_leg3, started from the second leg's end, train.init below). The weights are the mean of
# that leg's steps 2500, 2750 and 3000 (scripts/average_weights.py). The recipe, in order:
# configs/train/synth.yaml (from checkpoints/ablation/average.safetensors), synth_finetune.yaml,
# synth_leg3.yaml, then the mean: checkpoints/README.md. The model: section is what vismvs-infer
# and vismvs-export read.
model:
  stages:
  - feature_scale: 8
    depth_num: 32
    interval_scale: 4.0
  - feature_scale: 4
    depth_num: 16
    interval_scale: 2.0
  - feature_scale: 2
    depth_num: 8
    interval_scale: 1.0
  fusion: visibility
data:
  layout: blended
  root: data/synth_train
  paths: null
  scenes: []
  scene_list: training_list.txt
  lights: []
  mode: train
  num_src: 5
  max_d: 128
  interval_scale: 1.0
  range_from_max: false
  resize:
    kind: keep
  crop: null
  random_sources: true
  random_sources_from: 5
  num_src_min: 1
  augment: true
  allow_fewer: false
  skip_invalid: true
val:
  layout: blended
  root: data/synth_train
  paths: null
  scenes: []
  scene_list: validation_list.txt
  lights: []
  mode: val
  num_src: 3
  max_d: 128
  interval_scale: 1.0
  range_from_max: false
  resize:
    kind: keep
  crop: null
  random_sources: false
  random_sources_from: 10
  num_src_min: null
  augment: false
  allow_fewer: false
  skip_invalid: true
train:
  run_dir: runs/synth_leg3
  steps: 3000
  batch_size: 1
  learning_rate: 0.00025
  lr_milestones:
  - 0.4
  - 0.7
  lr_factor: 0.5
  betas:
  - 0.9
  - 0.999
  eps: 1e-8
  weight_decay: 0.0
  stage_weights:
  - 0.5
  - 1.0
  - 2.0
  seed: 9
  threads: 2
  device: cpu
  workers: 1
  checkpoint_every: 50
  keep_last: 2
  validate_every: 250
  val_samples: 40
  log_every: 10
  init: runs/synth_finetune/step_00001500.safetensors

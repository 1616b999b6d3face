# The third leg of the recipe behind checkpoints/vismvsnet-synth.safetensors (checkpoints/README.md):
# from the second leg's end (configs/train/synth_finetune.yaml, step 1500; 3500 in all), a warm
# restart of the rate. The second leg had flattened at 6.25e-5; this leg goes back to 2.5e-4, with
# fresh Adam moments and a new data order (seed 9), for 3000 steps, halved at 40 % and 70 % (1200,
# 2100). The shipped weights are the mean of its steps 2500, 2750 and 3000.
#   TRAIN_CONFIG=configs/train/synth_leg3.yaml bash scripts/train_synth.sh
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
  run_dir: runs/synth_leg3
  init: runs/synth_finetune/step_00001500.safetensors
  steps: 3000
  batch_size: 1
  learning_rate: 2.5e-4
  lr_milestones: [0.4, 0.7]
  lr_factor: 0.5
  stage_weights: [0.5, 1.0, 2.0]
  seed: 9
  threads: 2
  device: cpu
  workers: 1
  checkpoint_every: 50
  keep_last: 2
  validate_every: 250
  val_samples: 40
  log_every: 10

# The shipped demo checkpoint (checkpoints/demo.safetensors): synthetic scenes rendered by
#   vismvs-synth --out data/synth_demo --scenes 60 --views 10 --width 160 --height 128 --seed 1
# (54 training scenes, 6 unseen validation scenes), trained on 2 CPU cores with
#   vismvs-train --config configs/train/demo.yaml
# The paper's cascade, loss and optimiser; small images and few steps so that it fits the hour.
model:
  stages:
    - {feature_scale: 8, depth_num: 32, interval_scale: 4}
    - {feature_scale: 4, depth_num: 16, interval_scale: 2}
    - {feature_scale: 2, depth_num: 8, interval_scale: 1}
  fusion: visibility
data:
  layout: blended
  root: data/synth_demo
  scene_list: training_list.txt
  mode: train
  num_src: 3
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: true
val:
  layout: blended
  root: data/synth_demo
  scene_list: validation_list.txt
  mode: val
  num_src: 3
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
train:
  run_dir: runs/demo
  steps: 500
  batch_size: 1
  learning_rate: 1.0e-3
  lr_milestones: [0.625, 0.75, 0.875]
  lr_factor: 0.5
  stage_weights: [0.5, 1.0, 2.0]
  seed: 1
  threads: 2
  device: cpu
  workers: 1
  checkpoint_every: 20
  keep_last: 3
  validate_every: 40
  val_samples: 12
  log_every: 5

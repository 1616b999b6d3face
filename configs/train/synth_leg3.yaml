# The third leg of the long synthetic run: from the shipped checkpoint (the second leg's end,
# configs/train/synth_finetune.yaml, step 3500 in all), a warm restart of the rate. The second leg
# flattened at 6.25e-5 (< 1 interval +1.1 points in its last 1000 steps); this leg goes back to
# 2.5e-4, with fresh Adam moments and a new data order (seed 9), for twice the steps (3000, halved
# at 40 % and 70 %: 1200, 2100). The second leg's restart at the same rate lost a little for 250
# steps and gained from 500 on.
# train.init held step 3500 when this leg started; the file later held this leg's step 2000 (5500
# in all) and now holds the mean of its steps 2500, 2750 and 3000 (checkpoints/README.md). The leg
# has ended (step 3000); to redo it exactly, start it from the second leg's end (vismvs-train
# --init runs/synth_finetune/step_00001500.safetensors). The run goes on with
# configs/train/synth_leg4.yaml.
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
  root: ../../data/synth_train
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
  root: ../../data/synth_train
  scene_list: validation_list.txt
  mode: val
  num_src: 3
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
train:
  run_dir: ../../runs/synth_leg3
  init: ../../checkpoints/vismvsnet-synth.safetensors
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

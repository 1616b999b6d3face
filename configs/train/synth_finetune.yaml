# The second leg of the long synthetic run behind checkpoints/vismvsnet-synth.safetensors: a
# warm start from the first leg's best weights (configs/train/synth.yaml, step 2000 of 3000) on the
# same data, for the low-rate end of the schedule. Sessions on fresh machines lose the first leg's
# run directory, so this leg cannot be an exact resume of it; it restarts Adam's moments and the
# data order (seed 8 draws a new order, so the first leg's first samples are not replayed) and
# takes its rate from where the first leg was when its run stopped (2.5e-4, after the halving at
# 2250), halved at 40 % and 70 % of 1500 steps (600, 1050).
# train.init held the first leg's step-2000 weights when this leg started; the file later held this
# leg's last step, 1500 (3500 steps in all; configs/train/synth_leg3.yaml goes on from it), and now
# holds the third leg's step 2000. To redo this leg exactly, start it from the first leg's step-2000
# weights (vismvs-train --init runs/synth_from_average/step_00002000.safetensors).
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
  run_dir: ../../runs/synth_finetune
  init: ../../checkpoints/vismvsnet-synth.safetensors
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

# The ablation of the paper's Table 2 on our occlusion benchmark (docs/ablation.md).
# Variant "max_pool": the element-wise maximum of the pair volumes (no uncertainty loss), cascade 32/16/8.
# The five configs of configs/ablation/ differ only in model.fusion / model.stages and train.run_dir:
# same data, steps, schedule, seed and image size. scripts/ablation.sh renders the data and runs
# all five; the data is deterministic:
#   vismvs-synth --out data/ablation_train --scenes 120 --views 10 --width 160 --height 128 \
#     --seed 3000 --photos data/photos     (scene_000..107 train, scene_108..119 validate)
# 3 sources per sample drawn from the view's top 5 (the official trainer's count; fusion needs
# several views to differ), batch 1, Adam at 1e-3, halved at 60/80/90 % of the steps.
model:
  stages:
    - {feature_scale: 8, depth_num: 32, interval_scale: 4}
    - {feature_scale: 4, depth_num: 16, interval_scale: 2}
    - {feature_scale: 2, depth_num: 8, interval_scale: 1}
  fusion: max_pool
data:
  layout: blended
  root: ../../data/ablation_train
  scene_list: training_list.txt
  mode: train
  num_src: 3
  random_sources: true
  random_sources_from: 5
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: true
val:
  layout: blended
  root: ../../data/ablation_train
  scene_list: validation_list.txt
  mode: val
  num_src: 3
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
train:
  run_dir: ../../runs/ablation/max_pool
  steps: 1000
  batch_size: 1
  learning_rate: 1.0e-3
  lr_milestones: [0.6, 0.8, 0.9]
  lr_factor: 0.5
  stage_weights: [0.5, 1.0, 2.0]
  seed: 7
  threads: 1
  device: cpu
  workers: 1
  checkpoint_every: 100
  keep_last: 1
  validate_every: 250
  val_samples: 30
  log_every: 10

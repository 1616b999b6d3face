# The first leg of the recipe behind checkpoints/vismvsnet-synth.safetensors (checkpoints/README.md).
# Data (scripts/train_synth.sh renders it when missing; deterministic, so every machine gets the
# same bytes): 240 scenes of 12 views at 320x256, seeds 1000-1239, the default generator with photo
# textures (scripts/fetch_photos.sh), all four camera layouts;
#   vismvs-synth --out data/synth_train --scenes 240 --views 12 --width 320 --height 256 \
#     --seed 1000 --photos data/photos
# scene_000..scene_215 train, scene_216..scene_239 (24 unseen scenes) validate.
# The paper's cascade (32/16/8 hypotheses at 4/2/1 intervals), visibility fusion, loss weights
# 0.5/1/2 and Adam. Per sample, 1 to 5 sources (uniform count, mean 3: the official trainer's
# cost) drawn from the view's top 5 of pair.txt (the official trainer takes the top 3): the network
# sees two-view stereo, wide and narrow baselines and many-view fusion alike.
# Batch 1 on 2 CPU cores; a learning rate of 1e-3, halved at 50/75/90 % of the 3000 steps (1500,
# 2250, 2700); the run resumes exactly across sessions. The recipe goes on from its step 2000
# (configs/train/synth_finetune.yaml), so the run may be stopped once that step is written.
# Warm start (train.init): the average-fusion network of the ablation (checkpoints/ablation/
# average.safetensors, 1000 steps at 160x128, docs/ablation.md; the two fusions share every
# weight). From scratch, visibility fusion's first hundreds of steps are unstable (the untrained
# exp(-S) weights); from this start its validation < 1 interval reached 40 % in 250 steps, where
# the run from scratch had 8 % after 1250.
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
  run_dir: runs/synth_from_average
  init: checkpoints/ablation/average.safetensors
  steps: 3000
  batch_size: 1
  learning_rate: 1.0e-3
  lr_milestones: [0.5, 0.75, 0.9]
  lr_factor: 0.5
  stage_weights: [0.5, 1.0, 2.0]
  seed: 7
  threads: 2
  device: cpu
  workers: 1
  checkpoint_every: 50
  keep_last: 2
  validate_every: 250
  val_samples: 40
  log_every: 10

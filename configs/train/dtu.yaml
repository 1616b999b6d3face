# The paper's DTU training, as the official sh/dtu.py runs the official train.py:
# 3 sources, 128 hypotheses at 1.5 times the cam files' interval, the cascade's 32/16/8 hypotheses
# at 4/2/1 intervals, visibility fusion (`--mode soft`), stage weights 0.5/1/2, Adam lr 1e-3 halved
# at 62.5/75/87.5 % (train.py's `--lr` and `--boundaries` defaults) of 80 000 steps (160 000 samples
# at batch 2, sh/dir.json), images 1600x1200 resized to 800x600 and centre-cropped to 640x512, all
# seven lights, no augmentation (data/dtu.py's train_preproc has none).
# Data: the official Vis-MVSNet DTU layout under data/dtu (docs/datasets.md): Rectified/scanN/,
# Cameras/, Depths/scanN/. Scans: the usual 79 training and 18 validation scans of MVSNet's split
# (the official list/gen_mvs_list.ipynb); validation on light 3 (data/dtu.py's get_val_loader).
# vismvs-train --config configs/train/dtu.yaml [--resume]
model:
  stages:
    - {feature_scale: 8, depth_num: 32, interval_scale: 4}
    - {feature_scale: 4, depth_num: 16, interval_scale: 2}
    - {feature_scale: 2, depth_num: 8, interval_scale: 1}
  fusion: visibility
data:
  layout: dtu
  root: data/dtu
  scene_list: null
  scenes: [
    scan2, scan6, scan7, scan8, scan14, scan16, scan18, scan19, scan20, scan22, scan30, scan31,
    scan36, scan39, scan41, scan42, scan44, scan45, scan46, scan47, scan50, scan51, scan52, scan53,
    scan55, scan57, scan58, scan60, scan61, scan63, scan64, scan65, scan68, scan69, scan70, scan71,
    scan72, scan74, scan76, scan83, scan84, scan85, scan87, scan88, scan89, scan90, scan91, scan92,
    scan93, scan94, scan95, scan96, scan97, scan98, scan99, scan100, scan101, scan102, scan103,
    scan104, scan105, scan107, scan108, scan109, scan111, scan112, scan113, scan115, scan116,
    scan119, scan120, scan121, scan122, scan123, scan124, scan125, scan126, scan127, scan128
  ]
  lights: [0, 1, 2, 3, 4, 5, 6]
  mode: train
  num_src: 3
  max_d: 128
  interval_scale: 1.5
  resize: {kind: fixed, width: 800, height: 600}
  crop: {width: 640, height: 512}
  augment: false
val:
  layout: dtu
  root: data/dtu
  scene_list: null
  scenes: [
    scan3, scan5, scan17, scan21, scan28, scan35, scan37, scan38, scan40, scan43, scan56, scan59,
    scan66, scan67, scan82, scan86, scan106, scan117
  ]
  lights: [3]
  mode: val
  num_src: 3
  max_d: 128
  interval_scale: 1.5
  resize: {kind: fixed, width: 800, height: 600}
  crop: {width: 640, height: 512}
  augment: false
train:
  run_dir: runs/dtu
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

# Held-out test of the synthetic checkpoint (never used for training or validation):
#   vismvs-synth --out data/synth_test --scenes 8 --views 10 --width 320 --height 256 \
#     --seed 60000 --photos data/photos
#   vismvs-train --config configs/train/synth_test.yaml \
#     --evaluate checkpoints/vismvsnet-synth.safetensors --val-samples 0
# The test cascade (64/32/16 hypotheses at 4/2/1 intervals) and 4 sources, the first of pair.txt,
# on all 80 reference views of 8 scenes (seeds 60000-60007, all four camera layouts drawn).
# scripts/eval_synth.sh renders the data when missing and runs exactly this.
model:
  stages:
    - {feature_scale: 8, depth_num: 64, interval_scale: 4}
    - {feature_scale: 4, depth_num: 32, interval_scale: 2}
    - {feature_scale: 2, depth_num: 16, interval_scale: 1}
  fusion: visibility
# data: is not read by --evaluate; it names the same scenes so that the file is a valid config.
data:
  layout: blended
  root: ../../data/synth_test
  scenes: [scene_000, scene_001, scene_002, scene_003, scene_004, scene_005, scene_006, scene_007]
  mode: train
  num_src: 4
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
val:
  layout: blended
  root: ../../data/synth_test
  scenes: [scene_000, scene_001, scene_002, scene_003, scene_004, scene_005, scene_006, scene_007]
  mode: val
  num_src: 4
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
train:
  run_dir: ../../runs/synth_test
  steps: 1
  batch_size: 1
  threads: 2
  device: cpu
  workers: 1
  val_samples: 0

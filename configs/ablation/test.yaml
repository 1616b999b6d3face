# The held-out test of the ablation (docs/ablation.md): 16 scenes of 10 views at 160x128, seeds
# 61000-61015, never used for training or validation, all 160 reference views, 4 sources (the
# first of pair.txt). Each variant keeps its own network and hypotheses: scripts/ablation.sh runs
#   vismvs-train --config configs/ablation/test.yaml --evaluate checkpoints/ablation/V.safetensors \
#     --model-from-weights --val-samples 0 --json runs/ablation/V.test.json
# The data (rendered by scripts/ablation.sh when missing):
#   vismvs-synth --out data/ablation_test --scenes 16 --views 10 --width 160 --height 128 \
#     --seed 61000 --photos data/photos
# model: is replaced by the checkpoint's (--model-from-weights); it is here for a valid config.
model:
  fusion: visibility
# data: is not read by --evaluate; it names the same scenes so that the file is a valid config.
data:
  layout: blended
  root: ../../data/ablation_test
  scenes: [scene_000, scene_001, scene_002, scene_003, scene_004, scene_005, scene_006, scene_007, scene_008, scene_009, scene_010, scene_011, scene_012, scene_013, scene_014, scene_015]
  mode: train
  num_src: 4
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
val:
  layout: blended
  root: ../../data/ablation_test
  scenes: [scene_000, scene_001, scene_002, scene_003, scene_004, scene_005, scene_006, scene_007, scene_008, scene_009, scene_010, scene_011, scene_012, scene_013, scene_014, scene_015]
  mode: val
  num_src: 4
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
train:
  run_dir: ../../runs/ablation/test
  steps: 1
  batch_size: 1
  threads: 2
  device: cpu
  workers: 1
  val_samples: 0

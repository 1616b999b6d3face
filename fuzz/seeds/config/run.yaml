name: blended
max_d: 128
interval_scale: 1.06
stage_depths: [32, 16, 8]
mode: soft
train:
  learning_rate: 0.001
  milestones: [0.625, 0.75, 0.875]
  seed: 3
resume: ~

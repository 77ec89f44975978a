# Demo: SegFormer with b0 sizes (3.7 M parameters), random init, trained on CPU on the
# synthetic sample flight (synthetic defaults: 15 labelled 960x540 frames):
#   python -c "from synthetic import SyntheticConfig, generate_flight; generate_flight('runs/sample_flight', SyntheticConfig())"
#   udav segment train --config segformer-small --flight runs/sample_flight --out runs/seg-small
# (--config takes a path or the name of a shipped example.) Relative paths written in a
# config file resolve against the file's folder; --flight / --out against the working folder.
name: segformer-small
model:
  family: segformer
  variant: b0
  pretrained: null          # e.g. a local copy of nvidia/mit-b0; null = random init (recorded)
data:
  flights:                  # --flight DIR replaces the path and keeps these split settings
    - path: sample_flight
      n_test_frames: 4
  split:
    block_size: 2           # in labelled frames; the synthetic flight labels every 4th frame
    seed: 0
    val_fraction: 0.15
augment:
  scale_min: 0.8
  scale_max: 1.25
  max_angle_deg: 10
  class_balanced: 0.6       # 60% of the crops centred near a non-background object
train:
  epochs: 16               # ~6 min on 2 idle cores; --epochs 6 gives ~2 min (see README)
  batch_size: 8
  crop_size: 128
  crops_per_frame: 40
  lr: 0.0015
  weight_decay: 0.01
  warmup_fraction: 0.05
  schedule: poly
  class_weights: inverse_frequency
  class_weight_max: 8
  seed: 0
infer:
  mode: slide
  window: 544
  stride: 416
  batch_size: 1

# Second family for comparison: segmentation_models_pytorch Unet (encoder_weights=None, offline).
name: unet-resnet18
model:
  family: smp
  arch: Unet
  encoder_name: resnet18
data:
  flights: [{path: sample_flight, n_test_frames: 4}]   # --flight DIR replaces the path
  split: {block_size: 2, seed: 0, val_fraction: 0.15}
train:
  epochs: 12
  batch_size: 8
  crop_size: 192
  crops_per_frame: 8
  lr: 0.001
  class_weights: inverse_frequency
  seed: 0
infer: {mode: slide, window: 320, batch_size: 2}

# The paper's model: SegFormer-b5 fine-tuned on the non-test frames over nine classes.
# For a GPU: `accelerate launch -m pipeline.cli segment train --config segformer-b5.yaml --flight D1 --flight D2`
# Weights: point `pretrained` at a local folder holding nvidia/mit-b5 (or a fine-tuned
# SegFormer-b5); with `allow_download: true` transformers may fetch the Hub id when online.
name: segformer-b5
model:
  family: segformer
  variant: b5
  pretrained: nvidia/mit-b5
  allow_download: false
  require_weights: false   # true: fail instead of random init when the weights are missing
data:
  flights: []              # pass --flight FLIGHT_DIR (repeatable) or list {path: ...} here
  split:
    block_size: 10
    seed: 0
    val_fraction: 0.1
train:
  epochs: 40
  batch_size: 4
  crop_size: 640
  crops_per_frame: 4
  lr: 0.00006
  weight_decay: 0.01
  warmup_fraction: 0.05
  schedule: poly
  class_weights: inverse_frequency
  precision: auto          # bf16 on GPUs that support it, fp16 otherwise, fp32 on CPU
  grad_accum: 2
  seed: 0
infer:
  mode: slide
  window: 640
  stride: 427
  batch_size: 4

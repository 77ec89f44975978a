# QLoRA fine-tuning of Qwen2.5-VL-7B on PathGuides, sequentially D1 -> D2
# (paper, Sec. "Fine-Tuning Setup"). Values marked "paper" are the paper's; "ours" are
# choices the paper does not state.
#
#   udav finetune --config vlm/finetune/configs/qwen2.5-vl-7b-qlora.yaml \
#       --flight D1=/data/D1 --flight D2=/data/D2 --output-dir runs/ft
#   accelerate launch -m pipeline finetune --config ...      # several GPUs (DDP)
#
# Relative flight/model paths resolve against this file's folder, output_dir against
# the working directory.

model: Qwen/Qwen2.5-VL-7B-Instruct       # Hub id or a local folder
output_dir: runs/finetune-qwen2.5-vl-7b
precision: bf16                          # paper: BF16
gradient_checkpointing: true
seed: 0
save_every_steps: 10
keep_checkpoints: 2
merge_adapter: false                     # true: also save base+adapter merged (bf16)
device: auto

quant:                                   # paper: 4-bit NF4 with double quantisation
  load_in_4bit: true
  quant_type: nf4
  double_quant: true
  compute_dtype: bfloat16

lora:                                    # ours (not stated in the paper)
  r: 16
  alpha: 32
  dropout: 0.05
  target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
  language_only: true                    # vision tower frozen and unadapted
  bias: none

optim:
  optimizer: paged_adamw_8bit            # paper
  scheduler: cosine                      # paper
  warmup_ratio: 0.0                      # ours
  weight_decay: 0.0                      # ours
  max_grad_norm: 1.0                     # ours
  per_device_batch_size: 1
  effective_batch_size: 8                # paper: 8, through gradient accumulation

data:
  flights:
    # Paper split: D1 99 selected frames -> 69 train / 30 test, D2 94 -> 44 / 50,
    # in blocks of 10 consecutive frames (spatially separated train and test).
    - {name: D1, path: data/D1, n_test_frames: 30, block_size: 10, split_seed: 0}
    - {name: D2, path: data/D2, n_test_frames: 50, block_size: 10, split_seed: 0}
  max_pixels: 602112                     # paper: 768 visual tokens = 768 * 28 * 28
  min_pixels: 3136
  corridor_margin_frac: 0.25
  corridor_min_side_px: 112
  convention: input_px                   # answers in pixels of the resized Image 1
  n_waypoints: 16                        # paper: N = 16
  prompt_version: v1

stages:
  - name: d1
    label: D1
    train_flights: [D1]
    epochs: 3                            # paper
    learning_rate: 2.0e-4                # paper
    init: fresh
  - name: d1_d2
    label: D1 -> D2
    train_flights: [D2]
    epochs: 1                            # paper
    learning_rate: 5.0e-5                # paper
    init: previous                       # continue from the D1 adapter

eval:
  enabled: true
  zero_shot: true                        # the "zero-shot" rows
  split: test
  max_new_tokens: 512
  seed: 0

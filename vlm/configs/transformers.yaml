# udav plan vlm --config vlm/configs/transformers.yaml --queries FLIGHT --out runs/vlm.jsonl
backend: transformers
transformers:
  model: Qwen/Qwen2.5-VL-7B-Instruct   # or a local directory
  adapter: null                        # LoRA adapter folder from `udav finetune`
  dtype: auto                          # bf16 on CUDA
  load_in_4bit: false                  # NF4 + double quantisation (bitsandbytes, CUDA)
  local_files_only: true               # offline: never touch the network
  max_pixels: 602112
sampler:
  convention: input_px
  max_pixels: 602112
udav:
  k: 5
  k_ref: 5
  taus: [0.6]

# udav plan vlm --config vlm/configs/vllm.yaml --queries FLIGHT --out runs/vlm.jsonl
# Serve the model first, e.g.:
#   vllm serve Qwen/Qwen2.5-VL-7B-Instruct --limit-mm-per-prompt '{"image": 3}' \
#        --mm-processor-kwargs '{"max_pixels": 602112}'
# (a fine-tuned LoRA: --enable-lora --lora-modules d1=runs/lora_d1, then model: d1)
backend: openai
openai:
  model: Qwen/Qwen2.5-VL-7B-Instruct
  base_urls: [http://127.0.0.1:8000/v1]
  api_key_env: null          # e.g. VLLM_API_KEY when the server was started with --api-key
  max_concurrency: 4
  timeout_s: 180
  response_format: false     # true: guided JSON decoding with the 16-waypoint schema
sampler:
  convention: input_px       # Qwen2.5-VL answers in pixels of the resized input
  max_pixels: 602112         # 768 visual tokens (paper)
  reconsider_crop: none      # none | broad | peak (paper's ablation)
udav:
  k: 5
  k_ref: 5
  taus: [0.3, 0.5, 0.6, 0.7, 0.8, 1.0, 1.2]
  seed: 0
  batch_size: 16             # queries in flight together (concurrency across servers)

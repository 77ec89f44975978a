"""The offline tiny Qwen2.5-VL fixture loads through the real transformers loaders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from tests.tiny_qwen import QWEN_SPECIAL_TOKENS, tiny_qwen_dir  # noqa: F401


def test_tiny_qwen_loads_and_samples(tiny_qwen_dir: Path) -> None:  # noqa: F811
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    processor = AutoProcessor.from_pretrained(tiny_qwen_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_qwen_dir).eval()
    tok = processor.tokenizer
    # Special tokens are single tokens and the model's vision ids are the tokenizer's.
    for t in QWEN_SPECIAL_TOKENS:
        assert tok.tokenize(t) == [t]
    assert model.config.image_token_id == tok.convert_tokens_to_ids("<|image_pad|>")
    assert model.config.video_token_id == tok.convert_tokens_to_ids("<|video_pad|>")
    assert model.config.vision_start_token_id == tok.convert_tokens_to_ids("<|vision_start|>")
    assert tok.decode(tok.encode('{"waypoints": [[12, 34]]}')) == '{"waypoints": [[12, 34]]}'

    rng = np.random.default_rng(0)
    images = [Image.fromarray(rng.integers(0, 256, (112, 168, 3), dtype=np.uint8)) for _ in range(2)]
    messages = [
        {
            "role": "user",
            "content": [{"type": "image"}, {"type": "image"}, {"type": "text", "text": "Plan."}],
        }
    ]
    text = processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
    assert text.endswith("<|im_start|>assistant\n")
    enc = processor(text=[text], images=images, return_tensors="pt")
    assert {"pixel_values", "image_grid_thw", "mm_token_type_ids"} <= set(enc)
    # 112x168 px -> 8x12 patches of 14 px -> 4x6 = 24 merged tokens per image.
    assert enc["image_grid_thw"].tolist() == [[1, 8, 12], [1, 8, 12]]
    assert int((enc["input_ids"] == model.config.image_token_id).sum()) == 2 * 24

    torch.manual_seed(0)
    out = model.generate(**enc, do_sample=True, num_return_sequences=5, max_new_tokens=12)
    assert out.shape[0] == 5 and out.shape[1] > enc["input_ids"].shape[1]
    meta = json.loads((tiny_qwen_dir / "tiny_qwen.json").read_text())
    assert meta["token_ids"]["<|image_pad|>"] == model.config.image_token_id

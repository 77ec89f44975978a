"""A tiny, randomly initialised Qwen2.5-VL built offline for tests.

No model weights can be downloaded here, so tests that need the real transformers
loading code (``AutoProcessor.from_pretrained`` / ``Qwen2_5_VLForConditionalGeneration
.from_pretrained``) get a model directory built by :func:`build_tiny_qwen`:

- a byte-level BPE tokenizer (``tokenizers`` library, ~300 tokens) trained on a small
  corpus of digits, brackets, JSON punctuation and planning words, holding the Qwen
  special tokens (``<|im_start|>``, ``<|im_end|>``, ``<|endoftext|>``,
  ``<|vision_start|>``, ``<|vision_end|>``, ``<|image_pad|>``, ``<|video_pad|>``, ...),
  wrapped as a transformers fast tokenizer with a Qwen-style chat template;
- the Qwen2-VL image processor and a ``Qwen2VLVideoProcessor`` (the processor needs
  both), combined in a ``Qwen2_5_VLProcessor``;
- ``Qwen2_5_VLForConditionalGeneration`` with 2 text layers of width 32 and a
  2-block vision tower (patch 14, spatial merge 2), its image/video/vision token ids
  equal to the tokenizer's.

The image processor's default pixel budget is small (``TINY_MAX_PIXELS`` = 64 visual
tokens) so tests stay fast; callers that resize to their own budget pass
``max_pixels`` / ``size`` explicitly, exactly as they must for the real model.

Use the session fixture ``tiny_qwen_dir`` (import it into a test module or conftest
with ``from tests.tiny_qwen import tiny_qwen_dir  # noqa: F401``).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

#: Qwen2.5-VL's special tokens, in the order the real tokenizer adds them.
QWEN_SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

#: Total vocabulary size asked of the BPE trainer (bytes + merges + special tokens).
TINY_VOCAB_SIZE = 384
#: Patch side of the vision tower and the resize factor (patch * merge) of smart_resize.
TINY_PATCH_SIZE = 14
TINY_MERGE_SIZE = 2
#: Default pixel budgets of the tiny image processor: 4 .. 64 visual tokens of 28x28 px.
TINY_MIN_PIXELS = 4 * 28 * 28
TINY_MAX_PIXELS = 64 * 28 * 28
TINY_SEED = 0

# A Qwen2-VL style chat template (system default, image/video placeholders per content
# item, generation prompt). Written for this fixture; it renders the same layout as the
# Qwen2.5-VL instruct template for text and image content.
CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}"
    "{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}"
    "{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
    "{% endif %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}"
    "{{ message['content'] }}<|im_end|>\n"
    "{% else %}"
    "{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}"
    "{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}"
    "{{ content['text'] }}"
    "{% endif %}"
    "{% endfor %}"
    "<|im_end|>\n"
    "{% endif %}"
    "{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def _training_corpus() -> list[str]:
    """Small deterministic corpus so the BPE merges cover planning answers and prompts."""
    lines = [
        '{"waypoints": [[12, 34], [56, 78], [90, 123]], "decision": "keep"}',
        '```json\n{"waypoints": [{"x": 10.5, "y": 20.25}], "explanation": "avoid the tree"}\n```',
        "You are planning a path for a ground vehicle seen from a drone.",
        "Image 1 is the full frame. Image 2 is a crop of the start-target corridor.",
        "Return exactly 16 waypoints from start to target as JSON.",
        "keep shift reroute region uncertain previous predictions disagreed",
        "water barrier vehicle person animal rock bench tree background",
        "system user assistant",
    ]
    lines += [" ".join(str(i) for i in range(k, k + 40)) for k in range(0, 1000, 40)]
    lines += ["[" + ", ".join(f"[{i}, {2 * i + 1}]" for i in range(16)) + "]"]
    # The answer key and JSON punctuation are repeated so they win BPE merges.
    lines += ['{"waypoints": [[', "]], ", '"decision": "keep"}'] * 40
    return lines * 4


def _build_tokenizer():
    """Byte-level BPE (``tokenizers``) with the Qwen special tokens, as a fast tokenizer."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token=None, byte_fallback=False))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    trainer = trainers.BpeTrainer(
        vocab_size=TINY_VOCAB_SIZE,
        min_frequency=2,
        special_tokens=list(QWEN_SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_training_corpus(), trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        unk_token=None,
        bos_token=None,
        additional_special_tokens=list(QWEN_SPECIAL_TOKENS[1:]),
        model_max_length=32768,
        padding_side="left",
        clean_up_tokenization_spaces=False,
    )
    fast.chat_template = CHAT_TEMPLATE
    return fast


def build_tiny_qwen(out_dir: Path) -> Path:
    """Build and save a tiny random Qwen2.5-VL (model, tokenizer, processors) to ``out_dir``.

    Deterministic: the BPE training is deterministic and the weights are drawn after
    ``torch.manual_seed(TINY_SEED)`` (the global RNG state is restored afterwards).

    Returns ``out_dir``, loadable with ``AutoProcessor.from_pretrained(out_dir)`` and
    ``Qwen2_5_VLForConditionalGeneration.from_pretrained(out_dir)``.
    """
    import torch
    from transformers import (
        GenerationConfig,
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2_5_VLProcessor,
        Qwen2VLImageProcessor,
        Qwen2VLVideoProcessor,
    )

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tokenizer = _build_tokenizer()
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}

    size = {"shortest_edge": TINY_MIN_PIXELS, "longest_edge": TINY_MAX_PIXELS}
    image_processor = Qwen2VLImageProcessor(
        size=size,
        patch_size=TINY_PATCH_SIZE,
        temporal_patch_size=2,
        merge_size=TINY_MERGE_SIZE,
    )
    video_processor = Qwen2VLVideoProcessor(
        size=size,
        patch_size=TINY_PATCH_SIZE,
        temporal_patch_size=2,
        merge_size=TINY_MERGE_SIZE,
    )
    processor = Qwen2_5_VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=CHAT_TEMPLATE,
    )

    hidden = 32
    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": len(tokenizer),
            "hidden_size": hidden,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "num_key_value_heads": 1,
            "max_position_embeddings": 4096,
            "max_window_layers": 2,
            # head_dim 16 -> 8 rotary frequencies split over (t, h, w).
            "rope_parameters": {"rope_type": "default", "rope_theta": 1e6, "mrope_section": [2, 3, 3]},
            "bos_token_id": ids["<|endoftext|>"],
            "eos_token_id": ids["<|im_end|>"],
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": 2,
            "hidden_size": hidden,
            "intermediate_size": 64,
            "num_heads": 2,
            "patch_size": TINY_PATCH_SIZE,
            "spatial_merge_size": TINY_MERGE_SIZE,
            "temporal_patch_size": 2,
            "window_size": 112,
            "out_hidden_size": hidden,
            "fullatt_block_indexes": [1],
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )

    rng_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(TINY_SEED)
        model = Qwen2_5_VLForConditionalGeneration(config).eval()
    finally:
        torch.random.set_rng_state(rng_state)
    model.generation_config = GenerationConfig(
        bos_token_id=ids["<|endoftext|>"],
        eos_token_id=[ids["<|im_end|>"], ids["<|endoftext|>"]],
        pad_token_id=ids["<|endoftext|>"],
    )
    model.save_pretrained(out_dir)
    processor.save_pretrained(out_dir)
    (out_dir / "tiny_qwen.json").write_text(
        json.dumps({"built_by": "tests.tiny_qwen.build_tiny_qwen", "seed": TINY_SEED, "token_ids": ids})
    )
    return out_dir


@pytest.fixture(scope="session")
def tiny_qwen_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path to a tiny random Qwen2.5-VL directory, built once per test session."""
    return build_tiny_qwen(tmp_path_factory.mktemp("tiny_qwen"))

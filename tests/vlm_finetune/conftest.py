"""Fixtures of the fine-tuning tests: two synthetic flights and a tiny-model recipe."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from synthetic import SyntheticConfig, generate_flight
from tests.tiny_qwen import tiny_qwen_dir  # noqa: F401
from vlm.finetune.recipe import (
    DataConfig,
    EvalConfig,
    FinetuneConfig,
    FlightSource,
    LoraSettings,
    OptimConfig,
    QuantConfig,
    StageConfig,
)

#: Small views keep the tiny model's sequences short (16 visual tokens per image at most).
TEST_MAX_PIXELS = 16 * 28 * 28


@pytest.fixture(scope="session")
def second_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another synthetic flight (different seed and name), the "D2" of the tests."""
    cfg = SyntheticConfig.tiny(seed=11, name="S2")
    return generate_flight(tmp_path_factory.mktemp("second_flight") / "flight", cfg)


def flight_sources(d1: Path, d2: Path) -> tuple[FlightSource, FlightSource]:
    # 4 planning frames per flight, blocks of 1 frame: 3 train frames, 1 test frame.
    return (FlightSource(path=d1, name="D1", n_test_frames=1, block_size=1, split_seed=0),
            FlightSource(path=d2, name="D2", n_test_frames=1, block_size=1, split_seed=0))


def tiny_recipe(model_dir: Path, out: Path, d1: Path, d2: Path, **overrides: object) -> FinetuneConfig:
    """Plain LoRA (no 4-bit) on CPU, two samples per stage, a high lr so the loss falls fast.

    LoRA also adapts ``lm_head``: the random tiny model's frozen head has logits of
    std ~0.02, which LoRA on the transformer blocks alone cannot widen quickly.
    """
    cfg = FinetuneConfig(
        model=str(model_dir),
        output_dir=out,
        data=DataConfig(flights=flight_sources(d1, d2), max_pixels=TEST_MAX_PIXELS,
                        max_samples_per_stage=2),
        stages=(StageConfig("d1", ("D1",), epochs=2, learning_rate=2e-2, label="D1"),
                StageConfig("d1_d2", ("D2",), epochs=1, learning_rate=5e-3, init="previous",
                            max_steps=1, label="D1 -> D2")),
        quant=QuantConfig(load_in_4bit=False),
        lora=LoraSettings(r=8, alpha=16, dropout=0.0,
                          target_modules=("q_proj", "v_proj", "o_proj", "down_proj", "lm_head")),
        optim=OptimConfig(optimizer="adamw_torch", per_device_batch_size=1, effective_batch_size=1),
        eval=EvalConfig(max_queries_per_flight=1, max_new_tokens=16),
        precision="fp32",
        gradient_checkpointing=False,
        save_every_steps=2,
        device="cpu",
    )
    return replace(cfg, **overrides)  # type: ignore[arg-type]

"""The transformers backend on a tiny random Qwen2.5-VL built offline (tests/tiny_qwen.py).

The model is random, so its answers are garbage: the point is the real loading code,
K samples from one generate call, seeds, the parser's reasons and UDAV's handling.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from scenes.errors import BackendError
from tests.tiny_qwen import tiny_qwen_dir  # noqa: F401  (session fixture)
from vlm.parser import REASONS
from vlm.runner import records_for
from vlm.sampler import SamplerConfig, VlmSampler
from vlm.udav import UdavConfig

PIX = dict(min_pixels=4 * 28 * 28, max_pixels=16 * 28 * 28)


@pytest.fixture(scope="module")
def backend(tiny_qwen_dir: Path):  # noqa: F811
    from vlm.backends.transformers_backend import TransformersBackend, TransformersConfig

    return TransformersBackend(TransformersConfig(model=str(tiny_qwen_dir), device="cpu", **PIX))


class GenerateSpy:
    """Counts calls to the real model.generate and passes them through."""

    def __init__(self, model):
        self.model, self.inner, self.calls = model, model.generate, []

    def __enter__(self):
        def spy(*args, **kwargs):
            self.calls.append(kwargs)
            return self.inner(*args, **kwargs)

        self.model.generate = spy
        return self

    def __exit__(self, *exc):
        del self.model.generate


def _sampler(backend, max_tokens=8, **kw):
    return VlmSampler(backend, SamplerConfig(max_tokens=max_tokens, **PIX, **kw))


def test_k_samples_from_one_generate_call(backend, queries):
    assert backend.image_factor == 28 and backend.device == "cpu"
    with GenerateSpy(backend.model) as spy:
        batch = _sampler(backend, max_tokens=16).sample(queries[0], 5, seed=11)
    assert len(spy.calls) == 1
    call = spy.calls[0]
    assert call["num_return_sequences"] == 5 and call["do_sample"] is True
    assert call["temperature"] == 0.7 and call["top_p"] == 0.9 and call["top_k"] == 0
    assert len(batch.attempts) == 5
    assert batch.meta["tokens"]["prompt"] > 0 and batch.meta["tokens"]["completion"] > 0
    # random weights: garbage, marked invalid with a reason, never an exception
    for a in batch.attempts:
        assert a.raw is not None
        assert a.ok or a.reason in REASONS


def test_seeds_are_reproducible_and_greedy_is_deterministic(backend, queries):
    s = _sampler(backend)
    a = [x.raw for x in s.sample(queries[0], 2, seed=5).attempts]
    b = [x.raw for x in s.sample(queries[0], 2, seed=5).attempts]
    c = [x.raw for x in s.sample(queries[0], 2, seed=6).attempts]
    assert a == b and a != c
    with GenerateSpy(backend.model) as spy:
        g1, g2 = s.greedy(queries[0]), s.greedy(queries[0])
    assert spy.calls[0]["do_sample"] is False and spy.calls[0]["num_return_sequences"] == 1
    assert g1.attempts[0].raw == g2.attempts[0].raw


def test_udav_controller_handles_garbage(backend, queries):
    cfg = UdavConfig(k=2, k_ref=2, taus=(0.6,))
    (medoid, udav), = records_for("udav", _sampler(backend), cfg, queries[:1])
    # nothing valid from a random model: both stages ran and the record says why
    assert not medoid.ok and medoid.reason.startswith("no_valid_samples")
    assert not udav.ok and "reconsidered:" in udav.reason
    assert udav.u_max == float("inf") and udav.extra["reconsidered"]
    assert len(udav.extra["reconsideration"]["raw"]) == 2


def test_processor_budget_mismatch_is_caught(tiny_qwen_dir, queries):  # noqa: F811
    """A processor that would resize our images (smaller budget) must not silently shift answers."""
    from vlm.backends.transformers_backend import TransformersBackend, TransformersConfig

    small = TransformersBackend(TransformersConfig(model=str(tiny_qwen_dir), device="cpu",
                                                   min_pixels=4 * 28 * 28, max_pixels=4 * 28 * 28))
    with pytest.raises(BackendError, match="resized"):
        _sampler(small).sample(queries[0], 2, seed=0)


def test_lora_adapter_loads_through_peft(tiny_qwen_dir, tmp_path, queries):  # noqa: F811
    from peft import LoraConfig, get_peft_model
    from transformers import Qwen2_5_VLForConditionalGeneration

    from vlm.backends.transformers_backend import TransformersBackend, TransformersConfig

    base = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_qwen_dir)
    peft_model = get_peft_model(base, LoraConfig(r=2, lora_alpha=4, target_modules=["q_proj", "v_proj"]))
    peft_model.save_pretrained(tmp_path / "adapter")
    b = TransformersBackend(TransformersConfig(model=str(tiny_qwen_dir), device="cpu",
                                               adapter=str(tmp_path / "adapter"), **PIX))
    assert b.adapter_hash is not None and type(b.model).__name__.startswith("Peft")
    batch = _sampler(b).sample(queries[0], 2, seed=0)
    assert len(batch.attempts) == 2


def test_4bit_needs_cuda_and_missing_model_is_clear(tiny_qwen_dir, tmp_path):  # noqa: F811
    import torch

    from vlm.backends.transformers_backend import TransformersBackend, TransformersConfig

    if not torch.cuda.is_available():
        with pytest.raises(BackendError, match="CUDA"):
            TransformersBackend(TransformersConfig(model=str(tiny_qwen_dir), device="cpu",
                                                   load_in_4bit=True))
    with pytest.raises(BackendError, match="cannot load"):
        TransformersBackend(TransformersConfig(model=str(tmp_path / "nothing-here"), device="cpu",
                                               local_files_only=True))

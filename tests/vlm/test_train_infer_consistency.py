"""Fine-tuning must show the model exactly what the planner shows it (Prompt 1, I1, I2)."""

from __future__ import annotations

import numpy as np
import pytest

from vlm.backends import GenerationResult
from vlm.sampler import SamplerConfig, VlmSampler


class RecordingBackend:
    """Answers nothing useful; keeps every request (a test double of vlm.backends.Backend)."""

    model_id, adapter_hash, image_factor = "rec", None, 28

    def __init__(self):
        self.requests = []

    def generate(self, requests):
        self.requests += list(requests)
        return [GenerationResult(("none",) * r.params.n, 0.0) for r in requests]


@pytest.mark.parametrize("convention", ["input_px", "image1_px", "norm1000"])
def test_planner_prompt_and_views_equal_the_finetuning_ones(queries, convention):
    views = pytest.importorskip("vlm.finetune.views")
    backend = RecordingBackend()
    sampler = VlmSampler(backend, SamplerConfig(convention=convention, max_pixels=64 * 784))
    for q in queries:
        sampler.sample(q, 2, seed=0)
        req = backend.requests[-1]
        ft = views.initial_views(q.start_xy, q.target_xy, (360, 640), max_pixels=64 * 784,
                                 convention=convention)
        assert req.messages[-1]["content"][-1]["text"] == ft.prompt_text
        assert req.images[0].shape[:2] == (ft.view1.height, ft.view1.width)
        assert req.images[1].shape[:2] == (ft.view2.height, ft.view2.width)
        np.testing.assert_allclose(ft.answer_to_model(q.start_xy[None]),
                                   [ft.geometry.start_model])

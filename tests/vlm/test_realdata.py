"""The geometry and the HTTP sampler on real UAV frames (skipped when the data is absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scenes.frames import PlanningQuery
from tests._paths import REALDATA
from tests.vlm._server import ScriptedServer
from vlm.backends.openai_backend import OpenAIBackend, OpenAIConfig
from vlm.geometry import DEFAULT_MAX_PIXELS, corridor_box, prepare_view, smart_resize
from vlm.sampler import SamplerConfig, VlmSampler

REAL = REALDATA
FRAMES = [REAL / "drone_dataset_brighton_beach/images/DJI_0018.JPG",
          REAL / "odm_data_seneca/images/IMG_0506.jpg",
          REAL / "cosmonautd_Aerial_traversability/dataset/images/aerial01.jpg"]


def _present(p: Path) -> Path:
    if not p.is_file():
        pytest.skip(f"real data not available: {p}")
    return p


@pytest.mark.parametrize("path", FRAMES, ids=lambda p: p.parent.parent.name)
def test_real_frames_fit_the_768_token_budget(path):
    from scenes.images import read_rgb

    rgb = read_rgb(_present(path))
    h1, w1 = rgb.shape[:2]
    i1 = prepare_view(rgb, DEFAULT_MAX_PIXELS)
    assert i1.rgb.shape[:2] == smart_resize(h1, w1)
    assert i1.view.visual_tokens <= 768
    start, target = np.array([0.2 * w1, 0.8 * h1]), np.array([0.7 * w1, 0.3 * h1])
    i2 = prepare_view(rgb, DEFAULT_MAX_PIXELS, corridor_box(start, target, (h1, w1)))
    # the corridor crop sees its area at a higher resolution than Image 1 does
    assert i2.view.scale_xy[0] > i1.view.scale_xy[0]
    back = i1.view.view_to_image1(i1.view.image1_to_view(np.vstack([start, target])))
    np.testing.assert_allclose(back, np.vstack([start, target]), atol=1e-9)


def test_http_sampler_on_a_real_frame_maps_answers_back():
    path = _present(FRAMES[0])
    q = PlanningQuery("B/DJI_0018/1", "B", "DJI_0018", 1, np.array([800.0, 1800.0]),
                      np.array([3000.0, 600.0]), image_path=path)
    with ScriptedServer() as srv:
        backend = OpenAIBackend(OpenAIConfig(model="qwen-test", base_urls=(srv.url,), backoff_s=0.01))
        batch = VlmSampler(backend, SamplerConfig()).sample(q, 3, seed=0)
    assert srv.violations == []
    w, h = srv.image_sizes[0][0]
    assert (h, w) == smart_resize(2250, 4000)
    scale = 4000 / w
    for a in batch.attempts:
        assert a.ok
        np.testing.assert_allclose(a.xy_px[0], q.start_xy, atol=scale)
        np.testing.assert_allclose(a.xy_px[-1], q.target_xy, atol=scale)

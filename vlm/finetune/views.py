"""The initial-planning views and prompt of one query, computed from geometry only.

Training must show the model exactly what the planner shows it at inference: Image 1
(the full frame) and Image 2 (the start-target corridor crop), both resized with
Qwen2.5-VL's ``smart_resize`` to the pixel budget, and Prompt 1 with start, target and
the corridor box written in the model's answer convention. Everything here is built
from :mod:`vlm.geometry` and :mod:`vlm.prompts`; this module only composes them and
works from the image *size*, so a dataset of hundreds of frames is described without
decoding any pixels (they are read when a sample is encoded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vlm import geometry as geo
from vlm.prompts import PROMPT_VERSION, PromptGeometry, render_initial


@dataclass(frozen=True)
class InitialViews:
    """I1 / I2 views of a query and Prompt 1's geometry.

    Attributes:
        view1: the full frame as the model sees it.
        view2: the corridor crop as the model sees it.
        geometry: the prompt's numbers in the answer convention.
        convention: the answer convention.
        prompt_version: the Prompt 1 template version.
    """

    view1: geo.ModelView
    view2: geo.ModelView
    geometry: PromptGeometry
    convention: geo.Convention
    prompt_version: str = PROMPT_VERSION

    @property
    def prompt_text(self) -> str:
        return render_initial(self.geometry, self.prompt_version)

    def answer_to_model(self, xy_img1: ArrayLike) -> NDArray[np.float64]:
        """(N, 2) Image 1 pixels -> (N, 2) answer-convention coordinates."""
        return geo.to_model(xy_img1, self.view1, self.convention)

    def answer_to_image1(self, xy_model: ArrayLike) -> NDArray[np.float64]:
        return geo.to_image1(xy_model, self.view1, self.convention)


def _view(image1_size: tuple[int, int], crop_box: tuple[int, int, int, int], *,
          max_pixels: int, min_pixels: int) -> geo.ModelView:
    c0, r0, c1, r1 = crop_box
    h, w = geo.smart_resize(r1 - r0, c1 - c0, factor=geo.QWEN_FACTOR, min_pixels=min_pixels,
                            max_pixels=max_pixels)
    return geo.ModelView(image1_size, crop_box, h, w, geo.QWEN_FACTOR)


def initial_views(start_xy: ArrayLike, target_xy: ArrayLike, image1_size: tuple[int, int], *,
                  max_pixels: int = geo.DEFAULT_MAX_PIXELS, min_pixels: int = geo.DEFAULT_MIN_PIXELS,
                  convention: str = "input_px", margin_frac: float = 0.25,
                  min_side_px: int = 112, n: int = 16,
                  prompt_version: str = PROMPT_VERSION) -> InitialViews:
    """I1, I2 and Prompt 1's geometry for a start/target pair in an (H1, W1) frame.

    The views are the ones :func:`vlm.geometry.prepare_view` produces for the same
    crop boxes and budget (the dataset checks this when it encodes the pixels).
    """
    conv = geo.check_convention(convention)
    h1, w1 = image1_size
    view1 = _view((h1, w1), (0, 0, w1, h1), max_pixels=max_pixels, min_pixels=min_pixels)
    box2 = geo.corridor_box(start_xy, target_xy, (h1, w1), margin_frac=margin_frac,
                            min_side_px=min_side_px)
    view2 = _view((h1, w1), box2, max_pixels=max_pixels, min_pixels=min_pixels)
    x0, y0, x1, y1 = view2.crop_box_image1_xyxy()
    corners = geo.to_model([[x0, y0], [x1, y1]], view1, conv)
    bw, bh = geo.answer_bounds(view1, conv)
    s = geo.to_model(start_xy, view1, conv)[0]
    t = geo.to_model(target_xy, view1, conv)[0]
    pg = PromptGeometry(
        image1_size_model=(bw, bh),
        corridor_box_model=(float(corners[0, 0]), float(corners[0, 1]),
                            float(corners[1, 0]), float(corners[1, 1])),
        start_model=(float(s[0]), float(s[1])),
        target_model=(float(t[0]), float(t[1])),
        convention=conv,
        n=n,
    )
    return InitialViews(view1, view2, pg, conv, prompt_version)

"""Prompt templates, message layout and the answer schema."""

from __future__ import annotations

import re

import numpy as np
import pytest

from scenes.errors import ConfigError
from vlm.prompts import (
    PROMPT_VERSION,
    PromptGeometry,
    answer_schema,
    build_messages,
    load_template,
    render_initial,
    render_refine,
)

GEOM = PromptGeometry((1008.0, 560.0), (100.2, 50.0, 400.0, 300.7), (120.4, 80.0), (380.0, 290.0),
                      "input_px", 16)


def test_initial_prompt_states_geometry_and_format():
    text = render_initial(GEOM)
    assert "$" not in text
    assert "1008 x 560" in text and "[100, 50, 400, 301]" in text
    assert "starts at [120, 80]" in text and "target at [380, 290]" in text
    assert "exactly 16 ordered waypoints" in text
    for obstacle in ("water", "barriers", "rocks", "trees"):
        assert obstacle in text


def test_refine_prompt_names_region_and_decision():
    prev = np.column_stack([np.linspace(120, 380, 16), np.linspace(80, 290, 16)])
    text = render_refine(GEOM, first=4, last=8, region_box_model=(200, 100, 260, 180),
                         previous_model=prev, crop3_box_model=(190, 90, 270, 190))
    assert "$" not in text
    assert "waypoints 5 to 9 (of 1 to 16)" in text
    assert "[200, 100, 260, 180]" in text and "Image 3" in text and "[190, 90, 270, 190]" in text
    assert "Do not average or imitate" in text
    assert all(d in text for d in ("keep", "shift", "reroute"))
    assert text.count("], [") >= 15  # the previous path is listed
    plain = render_refine(GEOM, first=0, last=1, region_box_model=(0, 0, 1, 1))
    assert "Image 3" not in plain and "previous nominal path" not in plain


def test_unknown_version_is_a_config_error():
    assert load_template("initial", PROMPT_VERSION).template
    with pytest.raises(ConfigError):
        load_template("initial", "v999")


def test_messages_layout():
    msgs = build_messages("hello", 3, system="be brief")
    assert msgs[0]["role"] == "system"
    content = msgs[1]["content"]
    assert [c["type"] for c in content] == ["image", "image", "image", "text"]
    assert [c.get("image_index") for c in content[:3]] == [0, 1, 2]


def test_answer_schema():
    s = answer_schema(16, with_decision=True)
    assert s["properties"]["waypoints"]["minItems"] == 16 == s["properties"]["waypoints"]["maxItems"]
    assert s["properties"]["decision"]["enum"] == ["keep", "shift", "reroute"]
    assert "decision" not in answer_schema(16)["properties"]
    assert re.fullmatch(r"v\d+", PROMPT_VERSION)

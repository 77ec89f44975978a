"""Parser: known answers for each accepted form and failure reason, and hypothesis fuzz."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlm.parser import REASONS, parse_waypoints

W, H = 640.0, 480.0


def _pts(n=16):
    return [[10 + 20 * i, 20 + 10 * i] for i in range(n)]


def _parse(text, **kw):
    return parse_waypoints(text, n=kw.pop("n", 16), width=W, height=H, **kw)


@pytest.mark.parametrize("text", [
    json.dumps({"waypoints": _pts()}),
    json.dumps(_pts()),
    json.dumps([{"x": x, "y": y} for x, y in _pts()]),
    "Here is the path:\n```json\n" + json.dumps({"waypoints": _pts(), "decision": "Reroute"}) + "\n```\nDone.",
    "I think {the route} is: " + json.dumps({"path": [{"X": x, "Y": y} for x, y in _pts()]}) + " ok",
    "```\n" + json.dumps(_pts()) + "\n```",
])
def test_accepted_forms(text):
    r = _parse(text)
    assert r.ok, r
    np.testing.assert_array_equal(r.xy, np.array(_pts(), float))
    assert r.xy.shape == (16, 2) and r.mode == "strict"


def test_decision_and_explanation_are_kept():
    r = _parse(json.dumps({"decision": "SHIFT", "explanation": "around the rock", "waypoints": _pts()}))
    assert r.decision == "shift" and r.explanation == "around the rock"
    assert _parse(json.dumps({"decision": "maybe", "waypoints": _pts()})).decision is None


@pytest.mark.parametrize("text,reason", [
    ("I cannot see a path.", "no_json"),
    ("", "empty"),
    ("   \n", "empty"),
    ('{"waypoints": [[1, 2], [3, 4]', "bad_json"),
    ('{"answer": "left"}', "bad_shape"),
    ('{"waypoints": [[1, 2, 3], [3, 4, 5]]}', "bad_shape"),
    ('{"waypoints": [["1", "2"], ["3", "4"]]}', "bad_shape"),
    ('[[true, 1], [2, 3]]', "bad_shape"),
    (json.dumps(_pts(15)), "wrong_count"),
    (json.dumps(_pts(17)), "wrong_count"),
    ('[' + ", ".join(["[1, 2]"] * 15) + ', [NaN, 3]]', "non_finite"),
    ('[' + ", ".join(["[1, 2]"] * 15) + ', [1e400, 3]]', "non_finite"),
    (json.dumps(_pts()[:-1] + [[700, 10]]), "out_of_bounds"),
    (json.dumps(_pts()[:-1] + [[-1, 10]]), "out_of_bounds"),
])
def test_invalid_reasons(text, reason):
    r = _parse(text)
    assert not r.ok and r.xy is None
    assert r.reason == reason, r
    assert r.detail


def test_lenient_resamples_and_records_it():
    pts = [[0, 0], [100, 0], [100, 100]]
    r = _parse(json.dumps(pts), lenient=True)
    assert r.ok and r.mode == "resampled" and r.n_found == 3
    assert r.xy.shape == (16, 2)
    np.testing.assert_allclose(r.xy[0], [0, 0])
    np.testing.assert_allclose(r.xy[-1], [100, 100])
    np.testing.assert_allclose(r.xy[8], [100, 100 / 15 * 1], atol=1e-9)  # arc length 200/15*8 = 106.67
    assert _parse("[[1, 2]]", lenient=True).reason == "wrong_count"


def test_non_string_input_is_invalid_not_an_error():
    for value in (None, 3, b"[[1,2]]", ["x"]):
        assert parse_waypoints(value, n=2, width=10, height=10).reason == "no_json"


def test_deep_nesting_does_not_raise():
    r = _parse("[" * 100000 + "]" * 100000)
    assert not r.ok


def _check(r, n=16):
    if r.ok:
        assert r.reason is None and r.xy is not None and r.xy.shape == (n, 2)
        assert np.all(np.isfinite(r.xy))
        assert np.all((r.xy >= 0) & (r.xy <= [W, H]))
    else:
        assert r.xy is None and r.reason in REASONS


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=400), st.booleans())
def test_fuzz_text_never_raises(text, lenient):
    _check(_parse(text, lenient=lenient))


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=20) | st.dictionaries(
        st.sampled_from(["waypoints", "x", "y", "decision", "path", "k"]), inner, max_size=4),
    max_leaves=60)


@settings(max_examples=300, deadline=None)
@given(json_values, st.text(max_size=30), st.text(max_size=30), st.booleans())
def test_fuzz_json_structures_never_raise(value, before, after, lenient):
    text = before + json.dumps(value) + after
    _check(_parse(text, lenient=lenient))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(0, W), st.floats(0, H)), min_size=2, max_size=40), st.booleans())
def test_fuzz_valid_point_lists(points, fenced):
    text = json.dumps({"waypoints": [list(p) for p in points]})
    if fenced:
        text = "```json\n" + text + "\n```"
    strict = _parse(text)
    _check(strict)
    assert strict.ok == (len(points) == 16)
    lenient = _parse(text, lenient=True)
    assert lenient.ok

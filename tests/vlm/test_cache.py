"""The append-only response cache: keys, persistence, a killed writer's last line."""

from __future__ import annotations

import pytest

from scenes.errors import DataFormatError
from vlm.cache import ResponseCache, cache_key

BASE = dict(model_id="m", adapter_hash=None, prompt=[{"role": "user", "content": "hi"}],
            image_hashes=["abc"], sampling={"n": 5, "temperature": 0.7}, seed=1)


@pytest.mark.parametrize("change", [
    {"model_id": "m2"}, {"adapter_hash": "lora1"}, {"prompt": "other"}, {"image_hashes": ["abd"]},
    {"sampling": {"n": 5, "temperature": 0.8}}, {"seed": 2},
])
def test_every_field_changes_the_key(change):
    assert cache_key(**BASE) == cache_key(**BASE)
    assert cache_key(**{**BASE, **change}) != cache_key(**BASE)


def test_entries_persist_and_a_truncated_last_line_is_ignored(tmp_path):
    path = tmp_path / "c.jsonl"
    c = ResponseCache(path)
    c.put("k1", ["a", "b"], 1.5, {"prompt": 3})
    c.put("k2", ["c"], 0.5)
    with path.open("a") as fh:
        fh.write('{"key": "k3", "texts": ["d"')  # a kill while writing
    again = ResponseCache(path)
    assert len(again) == 2 and "k3" not in again
    hit = again.get("k1")
    assert hit is not None and hit.texts == ("a", "b") and hit.latency_s == 1.5 and hit.tokens == {"prompt": 3}
    assert again.get("nope") is None and (again.hits, again.misses) == (1, 1)
    again.put("k4", ["e"], 0.1)  # appends on a fresh line
    assert set(ResponseCache(path)._entries) == {"k1", "k2", "k4"}


def test_a_corrupt_line_in_the_middle_is_an_error(tmp_path):
    path = tmp_path / "c.jsonl"
    path.write_text('{"key": "a", "texts": []}\nnot json\n{"key": "b", "texts": []}\n')
    with pytest.raises(DataFormatError, match=":2:"):
        ResponseCache(path)

"""Old import paths of modules that left ``scenes/`` still work, with a DeprecationWarning."""

from __future__ import annotations

import importlib

import pytest

MOVED = [("scenes.synthetic", "synthetic", "generate_flight"),
         ("scenes.video", "ingest.video", "ingest_video"),
         ("scenes.labelme_ingest", "ingest.labelme", "ingest_labelme"),
         ("scenes.sampling", "planning.protocol", "TrajectorySampler"),
         ("scenes.predlog", "planning.log", "PredictionLog")]


@pytest.mark.parametrize(("old", "new", "name"), MOVED)
def test_old_path_warns_and_gives_the_same_object(old: str, new: str, name: str) -> None:
    with pytest.warns(DeprecationWarning, match=f"{old} is deprecated; import from {new}"):
        got = getattr(importlib.import_module(old), name)
    assert got is getattr(importlib.import_module(new), name)


def test_a_name_the_new_module_lacks_is_still_an_attribute_error() -> None:
    with pytest.warns(DeprecationWarning), pytest.raises(AttributeError):
        importlib.import_module("scenes.video").no_such_function  # noqa: B018

"""Terrain presets (synthetic/terrains.py): each kind's world has its own mix of objects."""

from __future__ import annotations

from collections import Counter

import pytest

from scenes.errors import ConfigError
from synthetic import SyntheticConfig
from synthetic.generate import FlightSimulator
from synthetic.terrains import TERRAINS, terrain_config


def _objects(kind: str, seed: int) -> Counter[str]:
    sim = FlightSimulator(None, terrain_config(kind, SyntheticConfig.tiny(seed=seed)))  # the world, no frames
    return Counter(o.label for o in sim.objects)


def test_each_terrain_kind_has_its_own_objects() -> None:
    seeds = (1, 2, 3)
    n = {k: sum((_objects(k, s) for s in seeds), Counter()) for k in ("meadow", "forest", "riverbed", "farm", "park")}
    assert n["forest"]["tree"] > 2 * n["meadow"]["tree"]
    assert n["riverbed"]["rock"] > 2 * n["meadow"]["rock"] and n["riverbed"]["bench"] == 0
    assert n["farm"]["barrier"] > 2 * n["meadow"]["barrier"] and n["farm"]["water"] <= n["meadow"]["water"]
    assert n["park"]["bench"] > 2 * n["meadow"]["bench"]
    assert len(TERRAINS) >= 6  # meadow and rocky (the demo's D1, D2) and four more


def test_the_default_world_is_unchanged_by_the_presets() -> None:
    """The meadow preset sets nothing: the demo's worlds are the worlds they were."""
    a = FlightSimulator(None, SyntheticConfig.tiny(seed=4))
    b = FlightSimulator(None, terrain_config("meadow", SyntheticConfig.tiny(seed=4)))
    assert (a.mask_world == b.mask_world).all() and b.cfg.terrain == "meadow"


def test_an_unknown_terrain_names_the_kinds() -> None:
    with pytest.raises(ConfigError, match="forest"):
        terrain_config("jungle")

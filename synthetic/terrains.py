"""Terrain kinds of the sample world: :class:`~synthetic.config.SyntheticConfig` presets.

Each kind is a set of config fields: its own mix of objects (the ``*_factor`` multipliers,
the stream's chance, rocks on the trail), its own trail (width, bends) and light (cloud and
canopy shadow through ``lighting``), and its own traffic (``crossers``, ``density``). The
demo's two flights are ``meadow`` (D1) and ``rocky`` (D2); the others widen the closed-loop
benchmark (``udav bench closedloop``) beyond one terrain:

* ``forest``: trees three times as dense, canopy shadow, a narrow winding path, few rocks;
* ``riverbed``: a dry bed with many rocks on and beside a wide track, a stream almost
  always, ponds, no benches, few trees;
* ``farm``: straight farm tracks with fences (four times the barriers), no ponds, animals
  crossing, few trees;
* ``park``: benches and ponds (three and two times), people crossing, a wide gentle path.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from scenes.errors import ConfigError
from synthetic.config import SyntheticConfig

TERRAINS: dict[str, dict[str, Any]] = {
    "meadow": {},
    "rocky": {"density": 1.4, "trail_width_m": 1.8, "trail_meander_m": 7.0, "trail_wavelength_m": (18.0, 36.0),
              "trail_obstacles_per_100m": 20.0, "crossers": 3, "lighting": 0.18},
    "forest": {"tree_factor": 3.0, "rock_factor": 0.4, "bench_factor": 0.0, "pond_factor": 0.5,
               "stream_chance": 0.3, "trail_width_m": 1.8, "trail_meander_m": 6.5,
               "trail_wavelength_m": (16.0, 34.0), "trail_obstacles_per_100m": 10.0, "lighting": 0.3},
    "riverbed": {"rock_factor": 3.0, "tree_factor": 0.3, "bench_factor": 0.0, "pond_factor": 1.5,
                 "stream_chance": 0.95, "trail_width_m": 2.8, "trail_meander_m": 4.0,
                 "trail_obstacles_per_100m": 26.0, "crossers": 1},
    "farm": {"barrier_factor": 4.0, "tree_factor": 0.3, "rock_factor": 0.5, "pond_factor": 0.0,
             "bench_factor": 0.0, "stream_chance": 0.2, "trail_meander_m": 2.0,
             "trail_wavelength_m": (40.0, 70.0), "trail_obstacles_per_100m": 8.0, "crossers": 3},
    "park": {"bench_factor": 3.0, "pond_factor": 2.0, "tree_factor": 1.3, "rock_factor": 0.3,
             "trail_width_m": 2.6, "trail_meander_m": 4.5, "trail_obstacles_per_100m": 6.0, "crossers": 3},
}
"""Terrain kind -> the SyntheticConfig fields it sets (``terrain`` itself is set too)."""


def terrain_config(kind: str, base: SyntheticConfig | None = None, **overrides: Any) -> SyntheticConfig:
    """``base`` (default ``SyntheticConfig()``) with terrain ``kind``'s fields, then ``overrides``."""
    if kind not in TERRAINS:
        raise ConfigError(f"{kind!r} is not a terrain kind.", key="terrain",
                          fix=f"choose one of {', '.join(TERRAINS)}")
    return replace(base or SyntheticConfig(), terrain=kind, **{**TERRAINS[kind], **overrides})

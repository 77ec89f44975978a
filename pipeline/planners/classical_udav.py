"""Classical UDAV: the UDAV machinery over the stochastic A* sampler.

K plans on cost maps drawn from the segmentation probabilities -> their medoid -> the
per-waypoint uncertainty -> reconsideration of the uncertain queries, at every swept tau in
one pass (:mod:`vlm.runner`, :class:`baselines.stochastic.StochasticAStarSampler`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.planners.astar import CLASSICAL
from pipeline.planners.registry import PlanJob, PlannerSpec, by_flight, test_queries
from scenes.errors import ConfigError
from scenes.frames import PlanningQuery
from scenes.io import file_hash
from scenes.methods import GRID_ASTAR


@dataclass(frozen=True)
class ClassicalUdav:
    """``planners.classical_udav``: UDAV over the stochastic A* sampler (K plans on cost maps
    drawn from the segmentation probabilities). ``sampler`` is a
    `baselines.stochastic.StochasticConfig` mapping; ``tau`` is the threshold the report's
    tables and figures use, ``taus`` the sweep (one pass).

    Range of tau: finite and >= 0, with no upper bound. u_i (Eq. normalized_uncertainty,
    :func:`vlm.consensus.normalized_uncertainty`) is the 95 % ellipse radius over the
    start-target distance, so it exceeds 1 when the samples spread wider than that distance;
    a tau above 1 reconsiders only such queries and is valid."""

    enabled: bool = True
    k: int = 5
    k_ref: int = 5
    taus: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2)
    tau: float = 0.05
    sampler: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau) and self.tau >= 0):
            raise ConfigError(f"tau must be a finite number >= 0 (u_i has no upper bound), got {self.tau!r}.",
                              key="tau", fix="set e.g. tau: 0.05, one of taus")
        if self.tau not in self.taus:
            raise ConfigError(f"tau {self.tau} is not among taus {list(self.taus)}.",
                              key="tau", fix="add it to taus")


def check(cfg: Any) -> None:
    """Needs the segmentation's probabilities; builds the sampler and UDAV settings now."""
    from baselines.stochastic import StochasticConfig
    from scenes.config import from_dict
    from vlm.udav import UdavConfig

    if not (cfg.segmentation.enabled and cfg.segmentation.source == "predicted"):
        raise ConfigError("classical UDAV samples cost maps from segmentation probabilities.",
                          key="planners.classical_udav.enabled",
                          fix="enable segmentation (source: predicted) or set enabled: false")
    cu = cfg.planners.classical_udav
    from_dict(StochasticConfig, dict(cu.sampler), prefix="planners.classical_udav.sampler.")
    try:
        UdavConfig(k=cu.k, k_ref=cu.k_ref, taus=tuple(cu.taus))
    except ConfigError as err:
        raise err.within("planners.classical_udav.", None, ("k", "k_ref", "taus")) from None


def jobs(ctx: Any) -> list[PlanJob]:
    from baselines.segmentation.infer import load_probabilities
    from baselines.stochastic import StochasticAStarSampler, StochasticConfig
    from costmaps.config import cost_config_from_dict
    from scenes.config import from_dict
    from vlm.runner import UdavPlanner
    from vlm.udav import UdavConfig

    cu = ctx.settings
    flights, queries = test_queries(ctx)
    seg = ctx.read("segment")
    ccfg = cost_config_from_dict(dict(ctx.cfg.costs))
    scfg = from_dict(StochasticConfig, dict(cu.sampler), prefix="planners.classical_udav.sampler.")
    ucfg = UdavConfig(k=cu.k, k_ref=cu.k_ref, taus=tuple(cu.taus), seed=ctx.cfg.seeds.sampling,
                      n=scfg.n_waypoints)
    out = []
    for name, qs in by_flight(queries).items():
        def probs_of(q: PlanningQuery, _f: str = name) -> np.ndarray:
            p, _names = load_probabilities(seg.probs_file(_f, q.frame_id))
            return p

        def digest(q: PlanningQuery, _f: str = name) -> str:
            path = seg.probs_file(_f, q.frame_id)
            return file_hash(path) if path.is_file() else "missing"

        sampler = StochasticAStarSampler(probs_of, ccfg, scfg, gsd_m=flights[name].gsd_m, digest=digest,
                                         name=GRID_ASTAR)
        out.append(PlanJob(UdavPlanner(sampler, "udav", ucfg), qs, f"cudav_{name}", name))
    return out


SPEC = PlannerSpec(
    name="cudav", section="classical_udav", settings=ClassicalUdav, jobs=jobs, check=check,
    config=("seeds.sampling", "costs"), reads=("data", "split", "segment"),
    description="classical UDAV (stochastic A*)", families={GRID_ASTAR: CLASSICAL}, swept=True,
    tau=lambda s, taus: float(s.tau))

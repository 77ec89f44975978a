"""SegFormer + A*: optimal grid A* on each test frame's cost map (the classical planner)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from eval.labels import FamilyLabels
from pipeline.planners.registry import PlanJob, PlannerSpec, by_flight, test_queries
from scenes.methods import GRID_ASTAR


@dataclass(frozen=True)
class AStarSettings:
    """``planners.astar``: grid A* on the cost maps (``connectivity`` 4 or 8)."""

    enabled: bool = True
    connectivity: int = 8

    def __post_init__(self) -> None:
        from scenes.errors import ConfigError

        if self.connectivity not in (4, 8):
            raise ConfigError(f"connectivity must be 4 or 8, got {self.connectivity}.",
                              key="connectivity")


def jobs(ctx: Any) -> list[PlanJob]:
    from baselines.astar_batch import (
        CostmapSource,
        GridAStarPlanner,
        PlanSettings,
        check_costmaps,
        frame_sizes,
    )

    s = ctx.settings
    flights, queries = test_queries(ctx)
    costmap = ctx.read("costmap")
    out = []
    for name, qs in by_flight(queries).items():
        planner = GridAStarPlanner(CostmapSource(costmap.flight_dir(name)),
                                   PlanSettings(connectivity=s.connectivity))
        check_costmaps(planner, qs, frame_sizes(qs))  # every map of every flight before anything is written
        out.append(PlanJob(planner, qs, f"astar_{name}", f"{planner.method}/{name}"))
    return out


#: Labels of the ``astar`` family: grid A* (kind PLAN) and the classical stochastic A* sampler.
CLASSICAL = FamilyLabels("Classical", plan="SegFormer + A*", udav="Classical UDAV", stem="classical")

SPEC = PlannerSpec(name="astar", settings=AStarSettings, jobs=jobs, required=True,
                   reads=("data", "split", "costmap"), description="SegFormer + A*",
                   families={GRID_ASTAR: CLASSICAL}, legacy={"astar_connectivity": "connectivity"})

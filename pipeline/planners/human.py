"""The human PathGuides as a planner: each test query's own PathGuide, one record per query.

They are the reference of the executed-track table's "Human" rows; against the PathGuides
they are the reference itself, so scoring leaves them out there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.planners.registry import PlanJob, PlannerSpec, test_queries
from scenes.frames import PlanningQuery
from scenes.io import stable_hash
from scenes.methods import HUMAN, Method
from scenes.records import PredictionRecord, Status


@dataclass(frozen=True)
class HumanSettings:
    """``planners.human``: write the human PathGuides as prediction records."""

    enabled: bool = True


class PathGuidePlanner:
    """The human PathGuide of each query (a :class:`planning.log.BatchPlanner`)."""

    name = "human PathGuides"
    batch_size: int | None = None
    method = str(Method.human())

    def _hash(self, q: PlanningQuery) -> str:
        assert q.reference is not None
        return stable_hash("pathguide", np.asarray(q.reference.xy_px))

    def expected(self, queries: Sequence[PlanningQuery]) -> dict[tuple[str, str], str]:
        return {(q.query_id, self.method): self._hash(q) for q in queries if q.reference is not None}

    def plan_batch(self, queries: Sequence[PlanningQuery]) -> list[PredictionRecord]:
        return [PredictionRecord(q.query_id, self.method, Status.OK, None, np.asarray(q.reference.xy_px),
                                 producer={"hash": self._hash(q), "source": "pathguides.json"})
                for q in queries if q.reference is not None]


def jobs(ctx: Any) -> list[PlanJob]:
    _, queries = test_queries(ctx)
    return [PlanJob(PathGuidePlanner(), [q for q in queries if q.reference is not None], "human", HUMAN)]


SPEC = PlannerSpec(name="human", settings=HumanSettings, jobs=jobs, required=True,
                   description="human PathGuides", families={})

"""A genuine test double of :class:`planning.protocol.TrajectorySampler`.

It draws K trajectories around the straight start-target line with isotropic Gaussian
noise of a per-query standard deviation, marks a scripted number of draws invalid,
and counts every call, so UDAV's control flow can be checked without a model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planning.protocol import SampleAttempt, SampleBatch, UncertainRegion
from scenes.frames import PlanningQuery
from scenes.io import stable_hash


def make_query(i: int = 1, start=(10.0, 10.0), target=(110.0, 10.0), flight: str = "F") -> PlanningQuery:
    return PlanningQuery(f"{flight}/frame{i:03d}/1", flight, f"frame{i:03d}", 1,
                         np.asarray(start, float), np.asarray(target, float))


def line(q: PlanningQuery, n: int = 16) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return q.start_xy[None] * (1 - t) + q.target_xy[None] * t


@dataclass
class FakeSampler:
    """Scripted stochastic sampler.

    sigma / sigma_ref: per query id noise std (px) of the initial / reconsidered draws.
    n_invalid / n_invalid_ref: per query id how many of the K draws are invalid.
    """

    name: str = "fake"
    n: int = 16
    sigma: dict[str, float] = field(default_factory=dict)
    sigma_ref: dict[str, float] = field(default_factory=dict)
    n_invalid: dict[str, int] = field(default_factory=dict)
    n_invalid_ref: dict[str, int] = field(default_factory=dict)
    offset_ref: tuple[float, float] = (0.0, 0.0)
    sample_calls: list[str] = field(default_factory=list)
    reconsider_calls: list[tuple[str, UncertainRegion]] = field(default_factory=list)
    greedy_calls: list[str] = field(default_factory=list)
    fail_after: int | None = None  # raise KeyboardInterrupt on this many total calls

    def fingerprint(self, query: PlanningQuery) -> str:
        """Everything scripted for ``query`` (the planner protocol's required provenance)."""
        qid = query.query_id
        return stable_hash(self.name, self.n, self.sigma.get(qid), self.sigma_ref.get(qid),
                           self.n_invalid.get(qid), self.n_invalid_ref.get(qid), self.offset_ref)

    def _tick(self) -> None:
        total = len(self.sample_calls) + len(self.reconsider_calls) + len(self.greedy_calls)
        if self.fail_after is not None and total >= self.fail_after:
            raise KeyboardInterrupt("simulated kill")

    def _draw(self, q: PlanningQuery, k: int, seed: int, sigma: float, n_bad: int,
              offset: tuple[float, float]) -> SampleBatch:
        rng = np.random.default_rng(seed)
        base = line(q, self.n) + np.asarray(offset)[None]
        atts = []
        for j in range(k):
            if j < n_bad:
                atts.append(SampleAttempt("invalid", "wrong_count", None, raw="[[1, 2]]"))
                continue
            xy = base + rng.normal(0.0, sigma, size=base.shape)
            xy[0], xy[-1] = q.start_xy, q.target_xy
            atts.append(SampleAttempt("ok", None, xy, raw="fake", decision="shift"))
        return SampleBatch(tuple(atts), 0.5, seed, {"tokens": {"prompt": 10, "completion": 20 * k}})

    def sample(self, query: PlanningQuery, k: int, seed: int) -> SampleBatch:
        self._tick()
        self.sample_calls.append(query.query_id)
        return self._draw(query, k, seed, self.sigma.get(query.query_id, 0.0),
                          self.n_invalid.get(query.query_id, 0), (0.0, 0.0))

    def reconsider(self, query: PlanningQuery, k: int, seed: int, region: UncertainRegion,
                   previous: SampleBatch) -> SampleBatch:
        self._tick()
        self.reconsider_calls.append((query.query_id, region))
        return self._draw(query, k, seed, self.sigma_ref.get(query.query_id, 0.0),
                          self.n_invalid_ref.get(query.query_id, 0), self.offset_ref)

    def greedy(self, query: PlanningQuery) -> SampleBatch:
        self._tick()
        self.greedy_calls.append(query.query_id)
        return self._draw(query, 1, 0, 0.0, self.n_invalid.get(query.query_id, 0), (0.0, 0.0))

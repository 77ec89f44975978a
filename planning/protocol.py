"""The contract between UDAV (model-agnostic, in `vlm/`) and any stochastic trajectory sampler.

A VLM backend (`vlm/`) and the classical stochastic A* sampler (`baselines/`) both
implement :class:`TrajectorySampler`; the UDAV controller only sees this protocol, so
`vlm` never imports `baselines` (docs/ARCHITECTURE.md, "Layers") and the pipeline composes them.
What the predictions log drives is a :class:`planning.log.BatchPlanner` (its ``expected``
carries each record's producer hash); a sampler's ``fingerprint`` is what the UDAV runner's
``expected`` builds those hashes from.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from scenes.frames import PlanningQuery


@dataclass(frozen=True)
class SampleAttempt:
    """One stochastic draw of a planner.

    Attributes:
        status: "ok" or a failure status ("invalid", "unreachable", ...).
        reason: why it is not ok (None when ok).
        xy_px: (N, 2) float64 waypoints in Image 1 pixels of the query frame, or None.
        raw: the raw model text (VLM) or a short description (classical).
        decision: keep / shift / reroute when a refinement answer states one.
        meta: anything else worth keeping (tokens, parse mode, snapped start...).
    """

    status: str
    reason: str | None
    xy_px: NDArray[np.float64] | None
    raw: str | None = None
    decision: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok" and self.xy_px is not None


@dataclass(frozen=True)
class SampleBatch:
    """K attempts from one call, with the call's wall time and provenance."""

    attempts: tuple[SampleAttempt, ...]
    latency_s: float
    seed: int
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class UncertainRegion:
    """The maximal contiguous run of waypoints with u_i > tau that holds the peak.

    Attributes:
        first, last: waypoint indices (0-based, inclusive) of the region.
        peak: index of the largest u_i.
        box_xyxy: (x0, y0, x1, y1) Image 1 pixels bounding the region's samples.
        u_peak: the peak normalised uncertainty.
    """

    first: int
    last: int
    peak: int
    box_xyxy: tuple[float, float, float, float]
    u_peak: float


@runtime_checkable
class Planner(Protocol):
    """What a per-query planner (grid A*, every sampler) must say about itself (the run contract).

    ``name`` is the method family of its records (:mod:`scenes.methods`). ``fingerprint``
    is required, with no fallback: a hash of every input that changes the planner's
    output for ``query`` (model id and adapter, prompt version, sampler settings, cost
    table and clearance, the digest of the image / cost map / probability file it reads).
    A resumed record is kept only when its producer hash, built from this, is current.
    """

    name: str

    def fingerprint(self, query: PlanningQuery) -> str:
        ...


@runtime_checkable
class TrajectorySampler(Planner, Protocol):
    """Anything that draws K stochastic N-waypoint trajectories for a query."""

    def sample(self, query: PlanningQuery, k: int, seed: int) -> SampleBatch:
        """Initial planning: K independent draws (Prompt 1 for a VLM)."""
        ...

    def reconsider(self, query: PlanningQuery, k: int, seed: int, region: UncertainRegion,
                   previous: SampleBatch) -> SampleBatch:
        """Reconsideration of the uncertain region (Prompt 2 for a VLM)."""
        ...

"""The UDAV controller over any :class:`planning.protocol.TrajectorySampler`.

Per query (paper, Method):

1. draw K samples (Prompt 1), keep the valid ones;
2. nominal path = their medoid (Eq. initial_medoid);
3. u_i (Eq. normalized_uncertainty), u_max = max_i u_i;
4. if u_max > tau: the region of u_i > tau holding the peak, K_ref reconsidered samples
   (Prompt 2) and their medoid W_ref;
5. final = W_med if u_max <= tau else W_ref (Eq. selective_replanning).

Expected failures are recorded, never hidden: fewer than 2 valid samples makes u
undefined and the query maximally uncertain (u_max = inf, always reconsidered); when
every reconsidered sample is invalid the initial medoid is kept and the record says
``stage = "fallback_initial"``; with no valid sample at all the record is ``invalid``
with the per-sample reasons.

A threshold sweep costs one pass: every query with u_max above the *smallest* tau is
reconsidered once, and each tau's result follows from u_max. (The region shown in
Prompt 2 is then the one at the smallest tau; for a single tau this is exact.)
Records and resumable planning over many queries: :mod:`vlm.runner`.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from planning.protocol import SampleBatch, TrajectorySampler, UncertainRegion
from scenes.errors import ConfigError
from scenes.frames import PlanningQuery
from scenes.io import stable_hash
from scenes.records import Status
from scenes.trajectory import resample_polyline
from vlm.consensus import medoid_index, normalized_uncertainty, peak_region


class VlmMode(StrEnum):
    """How a planner answers a query: one greedy answer (``DETERMINISTIC``), the medoid of K
    samples (``MEDOID``, Eq. initial_medoid), or the medoid with reconsideration of the
    uncertain queries at every swept tau (``UDAV``, Eq. selective_replanning; its records
    include the medoid's)."""

    DETERMINISTIC = "deterministic"
    MEDOID = "medoid"
    UDAV = "udav"

    @classmethod
    def of(cls, value: str) -> VlmMode:
        """``value`` as a mode; a one-line ConfigError naming the choices otherwise."""
        try:
            return cls(value)
        except ValueError:
            raise ConfigError(f"mode {value!r} is not one of {list(MODES)}.", key="mode",
                              fix=f"use {', '.join(MODES)}") from None


Mode = VlmMode | Literal["deterministic", "medoid", "udav"]
"""A mode as the enum or its value (the CLI and YAML give strings)."""
MODES: tuple[str, ...] = tuple(m.value for m in VlmMode)


@dataclass(frozen=True)
class UdavConfig:
    """UDAV settings (paper defaults: K = K_ref = 5, N = 16)."""

    k: int = field(default=5, metadata={"help": "initial stochastic samples K"})
    k_ref: int = field(default=5, metadata={"help": "reconsidered samples K_ref"})
    taus: tuple[float, ...] = field(default=(0.6,), metadata={"help": "thresholds tau (sweep)"})
    seed: int = field(default=0, metadata={"help": "base seed; per-query seeds derive from it"})
    n: int = field(default=16, metadata={"help": "waypoints per trajectory"})
    batch_size: int = field(default=8, metadata={"help": "queries per stage batch (HTTP concurrency)"})

    def __post_init__(self) -> None:
        if self.k < 1 or self.k_ref < 1:
            raise ConfigError(f"k and k_ref must be >= 1, got {self.k}, {self.k_ref}.", key="k")
        if not self.taus or any(not np.isfinite(t) or t < 0 for t in self.taus):
            raise ConfigError(f"taus must be finite non-negative numbers, got {self.taus}.", key="taus")
        if any(abs(t - round(t, 2)) > 1e-12 for t in self.taus) or len(set(self.taus)) != len(self.taus):
            raise ConfigError(f"taus {list(self.taus)} must be distinct with at most two decimals "
                              "(method names carry tau as udav_tau0.60).", key="taus",
                              fix="round each tau to two decimals")
        if self.n < 2 or self.batch_size < 1:
            raise ConfigError("n must be >= 2 and batch_size >= 1.", key="n")


def query_seed(base_seed: int, query_id: str, stage: str) -> int:
    """A stable 31-bit seed per (base seed, query, stage), so reruns hit the cache."""
    return int(stable_hash(base_seed, query_id, stage), 16) % (2**31 - 1)


@dataclass(frozen=True)
class Consensus:
    """Valid subset, medoid and uncertainty of one batch of samples.

    Attributes:
        batch: the sampler's batch (all attempts, valid or not).
        valid: indices of the valid attempts.
        samples: (len(valid), n, 2) Image 1 pixels of the valid attempts (resampled to n
            when a sampler returned another count; see ``notes``).
        medoid: index into ``batch.attempts`` of the medoid, or None with no valid sample.
        u: (n,) normalised uncertainty, or None with fewer than 2 valid samples.
        u_max: max u_i; inf with fewer than 2 valid samples.
        notes: recorded irregularities ("fewer_than_2_valid", "no_valid_samples", ...).
    """

    batch: SampleBatch
    valid: tuple[int, ...]
    samples: NDArray[np.float64]
    medoid: int | None
    u: NDArray[np.float64] | None
    u_max: float
    notes: tuple[str, ...] = ()

    @property
    def medoid_xy(self) -> NDArray[np.float64] | None:
        if self.medoid is None:
            return None
        return self.samples[self.valid.index(self.medoid)]

    def reason_summary(self) -> str:
        counts = Counter(a.reason or a.status for a in self.batch.attempts if not a.ok)
        return ", ".join(f"{k} x{v}" for k, v in sorted(counts.items())) or "no attempts"


def consensus(batch: SampleBatch, query: PlanningQuery, n: int = 16) -> Consensus:
    """Medoid (Eq. initial_medoid) and u (Eq. normalized_uncertainty) of a batch's valid samples."""
    notes: list[str] = []
    valid: list[int] = []
    arrays: list[NDArray[np.float64]] = []
    for i, a in enumerate(batch.attempts):
        if not a.ok:
            continue
        xy = np.asarray(a.xy_px, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.all(np.isfinite(xy)):
            notes.append(f"sample_{i}_malformed")
            continue
        if len(xy) != n:
            notes.append(f"sample_{i}_resampled_{len(xy)}_to_{n}")
            xy = resample_polyline(xy, n)
        valid.append(i)
        arrays.append(xy)
    samples = np.stack(arrays) if arrays else np.zeros((0, n, 2))
    if not valid:
        return Consensus(batch, (), samples, None, None, float("inf"), (*notes, "no_valid_samples"))
    med = valid[medoid_index(samples)]
    if len(valid) < 2:
        return Consensus(batch, tuple(valid), samples, med, None, float("inf"),
                         (*notes, "fewer_than_2_valid"))
    u = normalized_uncertainty(samples, query.start_xy, query.target_xy)
    return Consensus(batch, tuple(valid), samples, med, u, float(u.max()), tuple(notes))


def region_for(c: Consensus, query: PlanningQuery, tau: float, n: int = 16) -> UncertainRegion:
    """The Prompt 2 region of a query with u_max > tau.

    With fewer than 2 valid samples u is undefined: the whole interior is the region,
    its box spans start, target and any valid sample, and u_peak is inf.
    """
    if c.u is not None:
        region = peak_region(c.u, tau, c.samples)
        if region is None:
            raise ValueError(f"{query.query_id}: u_max {c.u_max} <= tau {tau}; nothing to reconsider")
        return region
    pts = np.vstack([query.start_xy[None], query.target_xy[None], c.samples.reshape(-1, 2)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return UncertainRegion(1, n - 2, n // 2, (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                           float("inf"))


@dataclass(frozen=True)
class UdavOutcome:
    """Everything UDAV did for one query (all thresholds of a sweep)."""

    query: PlanningQuery
    initial: Consensus
    seeds: dict[str, int]
    region: UncertainRegion | None = None
    region_tau: float | None = None
    reconsidered: Consensus | None = None


@dataclass(frozen=True)
class FinalChoice:
    """The result of Eq. (selective_replanning) at one tau."""

    status: str
    reason: str | None
    xy: NDArray[np.float64] | None
    stage: str  # initial | reconsidered | fallback_initial | none
    triggered: bool
    decision: str | None


def final_for_tau(out: UdavOutcome, tau: float) -> FinalChoice:
    """W_final (Eq. selective_replanning) at threshold ``tau`` from a one-pass outcome."""
    ini = out.initial
    if ini.u_max <= tau:
        return FinalChoice(Status.OK, None, ini.medoid_xy, "initial", False, None)
    ref = out.reconsidered
    if ref is None:
        raise ValueError(f"{out.query.query_id}: tau {tau} needs a reconsideration the run did not "
                         f"make (smallest swept tau {out.region_tau})")
    if ref.medoid is not None:
        dec = ref.batch.attempts[ref.medoid].decision
        return FinalChoice(Status.OK, None, ref.medoid_xy, "reconsidered", True, dec)
    if ini.medoid is not None:
        return FinalChoice(Status.OK, None, ini.medoid_xy, "fallback_initial", True, None)
    reason = (f"no_valid_samples (initial: {ini.reason_summary()}; "
              f"reconsidered: {ref.reason_summary()})")
    return FinalChoice(Status.INVALID, reason, None, "none", True, None)


# --------------------------------------------------------------------------- batching


def _sample_all(sampler: TrajectorySampler, items: list[tuple[PlanningQuery, int, int]]
                ) -> list[SampleBatch]:
    many = getattr(sampler, "sample_many", None)
    if callable(many):
        return list(many(items))
    return [sampler.sample(q, k, s) for q, k, s in items]


def _reconsider_all(sampler: TrajectorySampler,
                    items: list[tuple[PlanningQuery, int, int, UncertainRegion, SampleBatch]]
                    ) -> list[SampleBatch]:
    many = getattr(sampler, "reconsider_many", None)
    if callable(many):
        return list(many(items))
    return [sampler.reconsider(q, k, s, r, p) for q, k, s, r, p in items]


def run_udav_batch(sampler: TrajectorySampler, queries: Sequence[PlanningQuery], cfg: UdavConfig,
                   *, reconsider: bool = True) -> list[UdavOutcome]:
    """One pass of UDAV over a batch of queries (both stages batched for concurrency).

    With ``reconsider=False`` only the initial stage runs (the medoid baseline).
    """
    seeds = [{"initial": query_seed(cfg.seed, q.query_id, "initial"),
              "reconsider": query_seed(cfg.seed, q.query_id, "reconsider")} for q in queries]
    batches = _sample_all(sampler, [(q, cfg.k, s["initial"]) for q, s in zip(queries, seeds, strict=True)])
    initial = [consensus(b, q, cfg.n) for b, q in zip(batches, queries, strict=True)]
    outcomes = [UdavOutcome(q, c, s) for q, c, s in zip(queries, initial, seeds, strict=True)]
    if not reconsider:
        return outcomes
    tau_min = min(cfg.taus)
    todo = [i for i, c in enumerate(initial) if c.u_max > tau_min]
    items = []
    regions: dict[int, UncertainRegion] = {}
    for i in todo:
        q, c = queries[i], initial[i]
        regions[i] = region_for(c, q, tau_min, cfg.n)
        prev = dataclasses.replace(c.batch, meta={**c.batch.meta, "medoid_index": c.medoid,
                                                  "u": None if c.u is None else c.u.tolist()})
        items.append((q, cfg.k_ref, seeds[i]["reconsider"], regions[i], prev))
    refs = _reconsider_all(sampler, items)
    for i, b in zip(todo, refs, strict=True):
        outcomes[i] = dataclasses.replace(outcomes[i], region=regions[i], region_tau=tau_min,
                                          reconsidered=consensus(b, queries[i], cfg.n))
    return outcomes


def udav_query(sampler: TrajectorySampler, query: PlanningQuery, cfg: UdavConfig) -> UdavOutcome:
    """UDAV for a single query (see :func:`run_udav_batch`)."""
    return run_udav_batch(sampler, [query], cfg)[0]

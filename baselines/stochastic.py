"""The classical stochastic sampler: K A* plans on cost maps sampled from segmentation.

It implements :class:`planning.protocol.TrajectorySampler` by duck typing, so the UDAV
controller in ``vlm/`` can run its consensus (medoid, Eq. trajectory distance) and
uncertainty (Eq. normalized_uncertainty) over classical plans exactly as over VLM
samples; ``vlm`` is never imported here (docs/ARCHITECTURE.md, "Layers").

Two ways to draw a cost map from per-pixel class probabilities p (C, H, W):

* ``"class_draw"`` (default): one uniform u per ``block_px`` x ``block_px`` block,
  shared by the block's pixels; each pixel takes the class whose cumulative
  probability first exceeds u (inverse CDF of its own probabilities). Confident pixels
  keep their class, uncertain neighbours flip together, so obstacles appear or vanish
  as blobs rather than as salt-and-pepper noise. ``block_px = 1`` draws per pixel.
  The drawn mask goes through the class-cost table and the clearance layer.
* ``"lognormal"``: the class map stays the expected-cost map (lethal where the lethal
  mass reaches the threshold) and every finite class cost is multiplied by
  ``exp(sigma * z_c)``, z_c ~ N(0, 1) drawn per class and sample.

``reconsider`` re-plans with the uncertain region's box (``UncertainRegion.box_xyxy``
grown by ``refine_margin_px``) refined: ``refine="expected"`` puts the expected-cost map
there (the best estimate where the samples disagreed) while the rest of the map is
sampled anew; ``refine="full_res"`` draws the box at full resolution (``block_px = 1``).
Every draw comes from ``numpy.random.default_rng`` seeded from ``(seed, stage, k)``.
Unreachable or blocked samples are attempts with that status and A*'s reason.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from baselines.astar import AStarResult, plan
from costmaps.build import apply_clearance, base_cost_from_mask, expected_cost
from costmaps.config import CostConfig
from planning.protocol import SampleAttempt, SampleBatch, UncertainRegion
from scenes.coords import xy_to_rc
from scenes.errors import ConfigError, DataFormatError
from scenes.frames import PlanningQuery
from scenes.io import stable_hash, to_jsonable
from scenes.methods import GRID_ASTAR, check_family

ProbSource = Callable[[PlanningQuery], NDArray[np.floating]] | Mapping[str, NDArray[np.floating]]


@dataclass(frozen=True)
class StochasticConfig:
    """Settings of the stochastic A* sampler (see the module docstring)."""

    mode: Literal["class_draw", "lognormal"] = "class_draw"
    block_px: int = 8
    sigma: float = 0.3
    refine: Literal["expected", "full_res"] = "expected"
    refine_margin_px: float = 16.0
    n_waypoints: int = 16
    connectivity: int = 8
    snap_radius: float = 5.0
    weight: float = 1.0
    corner_cutting: bool = False
    shortcut: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("class_draw", "lognormal"):
            raise ConfigError(f"{self.mode!r} is not 'class_draw' or 'lognormal'.", key="mode")
        if self.refine not in ("expected", "full_res"):
            raise ConfigError(f"{self.refine!r} is not 'expected' or 'full_res'.", key="refine")
        if self.block_px < 1:
            raise ConfigError(f"{self.block_px} must be >= 1.", key="block_px")
        if not (self.sigma >= 0 and math.isfinite(self.sigma)):
            raise ConfigError(f"{self.sigma} must be a finite number >= 0.", key="sigma")
        if self.n_waypoints < 2:
            raise ConfigError(f"{self.n_waypoints} must be >= 2.", key="n_waypoints")
        if self.connectivity not in (4, 8):
            raise ConfigError(f"{self.connectivity} must be 4 or 8.", key="connectivity")
        if self.refine_margin_px < 0:
            raise ConfigError(f"{self.refine_margin_px} must be >= 0.", key="refine_margin_px")


def draw_class_mask(probs: NDArray[np.floating], block_px: int,
                    rng: np.random.Generator, cdf: NDArray[np.floating] | None = None) -> NDArray[np.uint8]:
    """(C, H, W) probabilities -> (H, W) uint8 class ids, one shared uniform per block;
    ``cdf``: their cumulative sum over classes, when the caller keeps it (K draws, one sum)."""
    c, h, w = probs.shape
    hb, wb = -(-h // block_px), -(-w // block_px)
    u = rng.random((hb, wb))
    u_px = np.repeat(np.repeat(u, block_px, axis=0), block_px, axis=1)[:h, :w]
    if cdf is None:
        cdf = np.cumsum(probs, axis=0)
    cls = (cdf <= u_px[None]).sum(axis=0)
    return np.minimum(cls, c - 1).astype(np.uint8)


class StochasticAStarSampler:
    """K A* plans on sampled cost maps; a :class:`planning.protocol.TrajectorySampler`.

    Args:
        probs: frame id -> (C, H, W) class probabilities, or a callable query -> probabilities
            (e.g. reading the segmentation model's softmax); C = ``len(cost_config.classes)``.
        cost_config: class-cost table, clearance and soft-cost settings.
        config: sampler settings.
        gsd_m: metres per pixel (needed when the clearance radii are in metres).
        digest: query -> hash of the probabilities it plans on (e.g. the NPZ file's hash).
            Required with a callable source; for a mapping the arrays themselves are hashed.
        name: method family of the records (``astar``: ``astar_medoid_k5``, ...).
    """

    def __init__(self, probs: ProbSource, cost_config: CostConfig | None = None,
                 config: StochasticConfig | None = None, *, gsd_m: float | None = None,
                 digest: Callable[[PlanningQuery], str] | None = None, name: str = GRID_ASTAR) -> None:
        if callable(probs) and digest is None:
            raise TypeError("a callable probability source needs digest= (query -> hash of the "
                            "probabilities it returns), so that records carry their provenance")
        self._probs = probs
        self.cost_config = cost_config or CostConfig()
        self.config = config or StochasticConfig()
        self.gsd_m = gsd_m
        self.name = check_family(name)
        self._digest = digest
        self._array_digests: dict[str, str] = {}
        self._cache: dict[str, tuple[NDArray[np.float64], NDArray[np.float32]]] = {}
        self._cdf: tuple[str, NDArray[np.float64]] | None = None
        self.settings_hash = stable_hash("stochastic-astar", to_jsonable(self.config),
                                         self.cost_config.table_hash(), self.gsd_m)

    def fingerprint(self, query: PlanningQuery) -> str:
        """Settings, cost table (with clearance), gsd and the digest of the query's probabilities."""
        if self._digest is not None:
            src = self._digest(query)
        else:
            assert not callable(self._probs)
            key = query.frame_id
            if key not in self._array_digests:
                arr = self._probs.get(key)
                self._array_digests[key] = "missing" if arr is None else stable_hash(np.asarray(arr))
            src = self._array_digests[key]
        return stable_hash(self.settings_hash, src)

    # ------------------------------------------------------------------ maps
    def _frame(self, query: PlanningQuery) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
        key = query.frame_id
        if key not in self._cache:
            if callable(self._probs):
                raw = self._probs(query)
            else:
                if key not in self._probs:
                    raise DataFormatError(f"no class probabilities for frame {key!r} "
                                          f"(query {query.query_id}).",
                                          fix="run segmentation on this frame first")
                raw = self._probs[key]
            p: NDArray[np.float64] = np.asarray(raw, dtype=np.float64)
            soft = expected_cost(p, self.cost_config)
            self._cache = {key: (p, soft)}  # one frame at a time: queries come frame by frame
            self._cdf = None
        return self._cache[key]

    def _cdf_of(self, query: PlanningQuery) -> NDArray[np.float64]:
        """The cumulative class probabilities of the query's frame, summed once for all draws."""
        probs, _ = self._frame(query)
        if self._cdf is None or self._cdf[0] != query.frame_id:
            self._cdf = (query.frame_id, np.cumsum(probs, axis=0))
        return self._cdf[1]

    def _sampled_base(self, probs: NDArray[np.float64], soft: NDArray[np.float32],
                      rng: np.random.Generator, block_px: int,
                      cdf: NDArray[np.float64] | None = None) -> NDArray[np.float32]:
        if self.config.mode == "class_draw":
            return base_cost_from_mask(draw_class_mask(probs, block_px, rng, cdf), self.cost_config)
        costs = np.array(self.cost_config.class_costs(), dtype=np.float64)
        finite = np.isfinite(costs)
        z = rng.standard_normal(len(costs))
        table = np.where(finite, costs * np.exp(self.config.sigma * z), np.inf)
        perturbed = {n: (float(v) if np.isfinite(v) else "lethal")
                     for n, v in zip(self.cost_config.classes, table, strict=True)}
        from dataclasses import replace

        base = expected_cost(probs, replace(self.cost_config, costs=perturbed))
        return np.where(np.isfinite(soft), base, np.inf).astype(np.float32)

    def sample_cost(self, query: PlanningQuery, rng: np.random.Generator,
                    region_box: tuple[int, int, int, int] | None = None) -> NDArray[np.float32]:
        """One sampled (H, W) float32 cost map; ``region_box`` (r0, c0, r1, c1) is refined."""
        probs, soft = self._frame(query)
        cdf = self._cdf_of(query) if self.config.mode == "class_draw" else None
        base = self._sampled_base(probs, soft, rng, self.config.block_px, cdf)
        if region_box is not None:
            r0, c0, r1, c1 = region_box
            if self.config.refine == "expected":
                base[r0:r1, c0:c1] = soft[r0:r1, c0:c1]
            else:
                fine = self._sampled_base(probs[:, r0:r1, c0:c1], soft[r0:r1, c0:c1], rng, 1,
                                          None if cdf is None else cdf[:, r0:r1, c0:c1])
                base[r0:r1, c0:c1] = fine
        return apply_clearance(base, self.cost_config, gsd_m=self.gsd_m)

    # ------------------------------------------------------------- attempts
    def _attempt(self, query: PlanningQuery, cost: NDArray[np.float32], seed_info: list[int]
                 ) -> SampleAttempt:
        cfg = self.config
        res: AStarResult = plan(cost, xy_to_rc(query.start_xy), xy_to_rc(query.target_xy),
                                connectivity=cfg.connectivity, snap_radius=cfg.snap_radius,
                                weight=cfg.weight, corner_cutting=cfg.corner_cutting,
                                shortcut=cfg.shortcut, frame_id=query.frame_id)
        meta = {"seed": seed_info, "cost": res.cost if res.ok else None, "expanded": res.expanded,
                "start_used_rc": res.start_used_rc, "goal_used_rc": res.goal_used_rc,
                "start_snap_px": res.start_snap_px, "goal_snap_px": res.goal_snap_px}
        if not res.ok:
            return SampleAttempt(str(res.status), res.reason, None, raw=f"astar {res.status}",
                                 meta=meta)
        wp = res.waypoints(cfg.n_waypoints)
        assert wp is not None
        return SampleAttempt("ok", None, np.array(wp.xy_px), raw=f"astar cost={res.cost:.6g}",
                             meta=meta)

    def _batch(self, query: PlanningQuery, k: int, seed: int, stage: int,
               box: tuple[int, int, int, int] | None) -> SampleBatch:
        if k < 1:
            raise DataFormatError(f"k must be >= 1, got {k}.")
        t0 = time.perf_counter()
        attempts = []
        for i in range(k):
            rng = np.random.default_rng([seed, stage, i])
            cost = self.sample_cost(query, rng, box)
            attempts.append(self._attempt(query, cost, [seed, stage, i]))
        return SampleBatch(tuple(attempts), time.perf_counter() - t0, seed,
                           {"sampler": self.name, "mode": self.config.mode,
                            "stage": "initial" if stage == 0 else "reconsider",
                            "region_box_rc": box, "settings_hash": self.settings_hash})

    def sample(self, query: PlanningQuery, k: int, seed: int) -> SampleBatch:
        """K independent plans on K sampled cost maps."""
        return self._batch(query, k, seed, 0, None)

    def reconsider(self, query: PlanningQuery, k: int, seed: int, region: UncertainRegion,
                   previous: SampleBatch) -> SampleBatch:
        """K_ref plans with the uncertain region refined (see the module docstring)."""
        probs, _ = self._frame(query)
        _, h, w = probs.shape
        m = self.config.refine_margin_px
        x0, y0, x1, y1 = region.box_xyxy
        r0 = int(max(0, math.floor(min(y0, y1) - m)))
        r1 = int(min(h, math.ceil(max(y0, y1) + m) + 1))
        c0 = int(max(0, math.floor(min(x0, x1) - m)))
        c1 = int(min(w, math.ceil(max(x0, x1) + m) + 1))
        box = (r0, c0, r1, c1) if r1 > r0 and c1 > c0 else None
        batch = self._batch(query, k, seed, 1, box)
        batch.meta["previous_ok"] = sum(a.ok for a in previous.attempts)
        batch.meta["region"] = {"first": region.first, "last": region.last, "peak": region.peak,
                                "u_peak": region.u_peak}
        return batch

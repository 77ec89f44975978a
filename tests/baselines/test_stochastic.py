"""The stochastic A* sampler: protocol, determinism by seed, failures as attempts, reconsider."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.stochastic import StochasticAStarSampler, StochasticConfig, draw_class_mask
from costmaps.config import CostConfig
from planning.protocol import SampleBatch, TrajectorySampler, UncertainRegion
from scenes.classes import PAPER_CLASSES
from scenes.frames import PlanningQuery

ROCK = PAPER_CLASSES.index("rock")
H, W = 48, 64


def _probs(uncertain: float = 0.5) -> np.ndarray:
    """Background everywhere; a band of columns 28-35 that is rock with probability ``uncertain``,
    leaving a sure gap at rows 40-47 so a path always exists."""
    p = np.zeros((len(PAPER_CLASSES), H, W))
    p[0] = 1.0
    p[0, :40, 28:36] = 1.0 - uncertain
    p[ROCK, :40, 28:36] = uncertain
    return p


def _query(start=(5.0, 5.0), target=(60.0, 5.0), frame_id="f1") -> PlanningQuery:
    return PlanningQuery(f"fl/{frame_id}/1", "fl", frame_id, 1, np.array(start), np.array(target))


def test_implements_the_sampler_protocol():
    sampler = StochasticAStarSampler({"f1": _probs()})
    assert isinstance(sampler, TrajectorySampler)
    batch = sampler.sample(_query(), k=5, seed=3)
    assert isinstance(batch, SampleBatch) and len(batch.attempts) == 5 and batch.seed == 3
    for a in batch.attempts:
        assert a.ok and a.xy_px.shape == (16, 2)
        np.testing.assert_allclose(a.xy_px[0], [5, 5])
        np.testing.assert_allclose(a.xy_px[-1], [60, 5])
    assert batch.latency_s > 0 and batch.meta["settings_hash"] == sampler.settings_hash


@pytest.mark.parametrize("mode", ["class_draw", "lognormal"])
def test_deterministic_by_seed(mode: str):
    cfg = StochasticConfig(mode=mode, block_px=4, sigma=0.5)
    cost_cfg = CostConfig(costs={**CostConfig().costs, "water": 3.0})
    probs = _probs()
    probs[1, 10:20, 5:20] = 0.5  # uncertain water: finite, so lognormal has a cost to perturb
    probs[0, 10:20, 5:20] = 0.5
    a = StochasticAStarSampler({"f1": probs}, cost_cfg, cfg).sample(_query(), 6, seed=11)
    b = StochasticAStarSampler({"f1": probs}, cost_cfg, cfg).sample(_query(), 6, seed=11)
    c = StochasticAStarSampler({"f1": probs}, cost_cfg, cfg).sample(_query(), 6, seed=12)
    xa = [x.xy_px for x in a.attempts]
    assert all(np.array_equal(p, q) for p, q in zip(xa, [x.xy_px for x in b.attempts], strict=True))
    assert [x.meta["seed"] for x in a.attempts] == [[11, 0, i] for i in range(6)]
    distinct_a = {p.tobytes() for p in xa}
    distinct_c = {x.xy_px.tobytes() for x in c.attempts}
    assert len(distinct_a | distinct_c) > 1, "different seeds should give different plans"


def test_class_draw_respects_confident_pixels():
    probs = _probs(0.5)
    rng = np.random.default_rng(0)
    masks = np.stack([draw_class_mask(probs, 8, rng) for _ in range(40)])
    assert (masks[:, :, :28] == 0).all() and (masks[:, 40:] == 0).all()
    band = masks[:, :40, 28:36]
    frac = (band == ROCK).mean()
    assert 0.3 < frac < 0.7  # rock half of the time
    # One shared uniform per 8x8 block: the band's cells of a block (columns 28-31 lie in
    # block 3, 32-35 in block 4) are all rock or all background.
    for c0 in (28, 32):
        part = masks[:, :40, c0:c0 + 4].reshape(40, 5, 8, 4)
        assert ((part == ROCK).all(axis=(2, 3)) | (part == 0).all(axis=(2, 3))).all()


def test_unreachable_samples_are_attempts_with_reason():
    probs = np.zeros((len(PAPER_CLASSES), H, W))
    probs[0] = 1.0
    probs[0, :, 30:34] = 0.0
    probs[ROCK, :, 30:34] = 1.0  # a sure wall: every sample is unreachable
    batch = StochasticAStarSampler({"f1": probs}).sample(_query(), 3, seed=0)
    assert [a.status for a in batch.attempts] == ["unreachable"] * 3
    assert all(a.reason and a.xy_px is None and not a.ok for a in batch.attempts)
    blocked = StochasticAStarSampler({"f1": probs}, config=StochasticConfig(snap_radius=0)).sample(
        _query(start=(31.0, 10.0)), 2, seed=0)
    assert [a.status for a in blocked.attempts] == ["start_blocked"] * 2


@pytest.mark.parametrize("refine", ["expected", "full_res"])
def test_reconsider_returns_k_ref_attempts(refine: str):
    sampler = StochasticAStarSampler({"f1": _probs()}, config=StochasticConfig(refine=refine))
    q = _query()
    first = sampler.sample(q, 5, seed=1)
    region = UncertainRegion(first=4, last=10, peak=7, box_xyxy=(25.0, 0.0, 40.0, 30.0), u_peak=0.9)
    again = sampler.reconsider(q, 4, seed=1, region=region, previous=first)
    assert len(again.attempts) == 4 and all(a.ok for a in again.attempts)
    assert again.meta["stage"] == "reconsider" and again.meta["region_box_rc"] == (0, 9, 47, 57)
    assert [a.meta["seed"] for a in again.attempts] == [[1, 1, i] for i in range(4)]
    repeat = sampler.reconsider(q, 4, seed=1, region=region, previous=first)
    assert all(np.array_equal(a.xy_px, b.xy_px)
               for a, b in zip(again.attempts, repeat.attempts, strict=True))
    if refine == "expected":
        # In the box the expected-cost map replaces the draws: the band's lethal mass 0.5
        # reaches the threshold, so it is lethal in every sample and all plans agree.
        assert len({a.xy_px.tobytes() for a in again.attempts}) == 1


def test_missing_frame_probabilities_is_a_clear_error():
    from scenes.errors import DataFormatError

    with pytest.raises(DataFormatError, match="no class probabilities"):
        StochasticAStarSampler({"other": _probs()}).sample(_query(), 1, seed=0)


def test_callable_probability_source():
    calls = []

    def source(q: PlanningQuery) -> np.ndarray:
        calls.append(q.frame_id)
        return _probs()

    sampler = StochasticAStarSampler(source, digest=lambda q: f"probs-{q.frame_id}")
    sampler.sample(_query(), 2, seed=0)
    sampler.sample(_query(), 2, seed=1)
    assert calls == ["f1"]  # cached per frame

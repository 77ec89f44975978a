"""Planner fingerprints (planning.protocol.Planner): every input that changes a record changes it.

Covers the classical stochastic A* sampler, grid A* over a cost-map folder (with the
resumable ``plan_queries``) and the VLM sampler.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from baselines.astar_batch import CostmapSource, GridAStarPlanner, PlanSettings, plan_queries
from baselines.stochastic import StochasticAStarSampler, StochasticConfig
from costmaps.config import ClearanceConfig, CostConfig
from costmaps.io import load_costmap
from planning.protocol import Planner, TrajectorySampler
from scenes.classes import PAPER_CLASSES
from scenes.frames import PlanningQuery
from scenes.images import write_rgb
from scenes.records import read_predictions
from vlm.backends import GenerationResult
from vlm.sampler import SamplerConfig, VlmSampler

ROCK = PAPER_CLASSES.index("rock")
H, W = 48, 64


def probs(uncertain: float = 0.5) -> np.ndarray:
    """Background everywhere, a band of columns 28-35 that is rock with probability ``uncertain``."""
    p = np.zeros((len(PAPER_CLASSES), H, W))
    p[0] = 1.0
    p[0, :40, 28:36] = 1.0 - uncertain
    p[ROCK, :40, 28:36] = uncertain
    return p


def query(frame_id: str = "f1", index: int = 1, start=(5.0, 5.0), target=(60.0, 5.0),
          flight: str = "F", image: Path | None = None) -> PlanningQuery:
    return PlanningQuery(f"{flight}/{frame_id}/{index}", flight, frame_id, index, np.array(start),
                         np.array(target), image_path=image)


# ------------------------------------------------------------------ stochastic A*

def fp_stochastic(p: np.ndarray | None = None, cost: CostConfig | None = None,
                  cfg: StochasticConfig | None = None, gsd_m: float | None = None) -> str:
    src = {"f1": probs() if p is None else p}
    return StochasticAStarSampler(src, cost, cfg, gsd_m=gsd_m).fingerprint(query())


def test_stochastic_is_a_planner_with_a_stable_fingerprint():
    """An equal rebuild gives the same fingerprint; it is a short hex string."""
    s = StochasticAStarSampler({"f1": probs()})
    assert isinstance(s, Planner) and isinstance(s, TrajectorySampler)
    fp = s.fingerprint(query())
    assert fp == fp_stochastic() == s.fingerprint(query(index=2))  # same frame, same inputs
    assert len(fp) == 16 and int(fp, 16) >= 0
    assert fp_stochastic(probs().copy(), CostConfig(), StochasticConfig(), None) == fp


def test_stochastic_fingerprint_follows_the_probabilities():
    """Other probabilities (even a tiny change) give another fingerprint."""
    base = fp_stochastic()
    assert fp_stochastic(probs(0.6)) != base
    p = probs()
    p[0, 0, 0] = np.nextafter(1.0, 0.0)
    assert fp_stochastic(p) != base
    assert fp_stochastic(probs().astype(np.float32)) != base  # dtype is part of the digest


def test_stochastic_fingerprint_follows_the_cost_table_and_clearance():
    """A changed class cost, ignore cost or clearance changes the fingerprint."""
    base = fp_stochastic()
    assert fp_stochastic(cost=CostConfig(costs={**CostConfig().costs, "water": 3.0})) != base
    assert fp_stochastic(cost=CostConfig(costs={**CostConfig().costs, "background": 2.0})) != base
    assert fp_stochastic(cost=CostConfig(ignore_cost=7.0)) != base
    assert fp_stochastic(cost=CostConfig(clearance=ClearanceConfig(inscribed_radius=2.0))) != base
    assert fp_stochastic(cost=CostConfig(clearance=ClearanceConfig(inflation_radius=4.0))) != base
    # "lethal" and "inf" are the same cost: the same table
    assert fp_stochastic(cost=CostConfig(costs={**CostConfig().costs, "water": "inf"})) == base


def test_stochastic_fingerprint_follows_sampler_settings_and_gsd():
    """StochasticConfig fields and gsd_m enter the fingerprint."""
    base = fp_stochastic()
    others = {fp_stochastic(cfg=StochasticConfig(block_px=4)),
              fp_stochastic(cfg=StochasticConfig(mode="lognormal")),
              fp_stochastic(cfg=StochasticConfig(sigma=0.5)),
              fp_stochastic(cfg=StochasticConfig(n_waypoints=8)),
              fp_stochastic(cfg=StochasticConfig(refine="full_res")),
              fp_stochastic(gsd_m=0.05),
              fp_stochastic(gsd_m=0.1)}
    assert base not in others and len(others) == 7
    assert fp_stochastic(cfg=StochasticConfig(block_px=8)) == base  # the default, spelled out


def test_stochastic_fingerprint_differs_per_frame():
    """Queries on frames with other probabilities have other fingerprints; a missing frame too."""
    s = StochasticAStarSampler({"f1": probs(0.5), "f2": probs(0.9)})
    a, b, c = (s.fingerprint(query(f)) for f in ("f1", "f2", "f3"))
    assert len({a, b, c}) == 3


def test_callable_source_needs_a_digest():
    """A callable source without digest= is refused; with it, the digest's value counts."""
    with pytest.raises(TypeError, match="digest"):
        StochasticAStarSampler(lambda q: probs())
    digests = {"f1": "aaa"}
    s = StochasticAStarSampler(lambda q: probs(), digest=lambda q: digests[q.frame_id])
    fp_a = s.fingerprint(query())
    digests["f1"] = "bbb"
    fp_b = s.fingerprint(query())
    assert fp_a != fp_b
    same = StochasticAStarSampler(lambda q: probs(0.9), digest=lambda q: "bbb")
    assert same.fingerprint(query()) == fp_b  # only the digest speaks for the source
    other_cfg = StochasticAStarSampler(lambda q: probs(), None, StochasticConfig(block_px=2),
                                       digest=lambda q: "bbb")
    assert other_cfg.fingerprint(query()) != fp_b


# ------------------------------------------------------------------ grid A*

def write_cost(folder: Path, frame_id: str, value: float = 1.0, wall: bool = False) -> Path:
    """A (H, W) float32 cost map; ``wall`` puts a lethal column with a gap at the bottom."""
    c = np.full((H, W), value, np.float32)
    if wall:
        c[:40, 30] = np.inf
    path = folder / f"{frame_id}.npy"
    np.save(path, c)
    return path


@pytest.fixture()
def costdir(tmp_path: Path) -> Path:
    d = tmp_path / "costmaps"
    d.mkdir()
    write_cost(d, "f1")
    write_cost(d, "f2", wall=True)
    return d


def grid_queries() -> list[PlanningQuery]:
    return [query("f1", 1), query("f1", 2, start=(5.0, 40.0)),
            query("f2", 1), query("f2", 2, target=(60.0, 30.0))]


def test_plain_npy_is_a_cost_map(costdir: Path):
    """A float32 .npy of the frame size (no sidecar) loads as a cost map."""
    cm = load_costmap(costdir / "f2.npy")
    assert cm.cost.shape == (H, W) and cm.cost.dtype == np.float32
    assert np.isinf(cm.cost[0, 30]) and cm.cost[45, 30] == 1.0


def test_grid_fingerprint_follows_the_cost_map_file_and_settings(costdir: Path):
    """Other .npy content or other PlanSettings change the fingerprint; equal rebuilds do not."""
    q = query("f1")
    fp = GridAStarPlanner(CostmapSource(costdir)).fingerprint(q)
    planner = GridAStarPlanner(CostmapSource(costdir))
    assert isinstance(planner, Planner)
    assert planner.fingerprint(q) == fp == planner.fingerprint(query("f1", 3))
    assert planner.fingerprint(query("f2")) != fp
    assert planner.producer(q)["hash"] == fp
    for s in (PlanSettings(connectivity=4), PlanSettings(weight=2.0), PlanSettings(shortcut=True),
              PlanSettings(coarse_factor=4), PlanSettings(n_waypoints=8),
              PlanSettings(snap_radius=0.0), PlanSettings(corner_cutting=True)):
        assert GridAStarPlanner(CostmapSource(costdir), s).fingerprint(q) != fp
    assert GridAStarPlanner(CostmapSource(costdir), PlanSettings()).fingerprint(q) == fp
    write_cost(costdir, "f1", value=2.0)
    assert GridAStarPlanner(CostmapSource(costdir)).fingerprint(q) != fp
    write_cost(costdir, "f1", value=1.0)
    assert GridAStarPlanner(CostmapSource(costdir)).fingerprint(q) == fp  # content, not mtime
    assert GridAStarPlanner(CostmapSource(costdir)).fingerprint(query("nomap")) not in (fp, "")


def test_plan_queries_resumes_and_replans_only_stale_frames(costdir: Path, tmp_path: Path):
    """Rerun plans nothing; a rewritten cost map replans that frame's queries only."""
    out = tmp_path / "pred.jsonl"
    qs = grid_queries()
    ids = [(q.query_id, "astar") for q in qs]

    first = plan_queries(GridAStarPlanner(CostmapSource(costdir)), qs, out, progress=False)
    assert (first.planned, first.skipped, first.stale) == (4, 0, 0)
    assert first.status_counts == {"ok": 4}
    recs = read_predictions(out)
    assert [(r.query_id, r.method) for r in recs] == ids
    assert all(r.ok and r.waypoints is not None and len(r.waypoints) == 16 for r in recs)
    bytes_first = out.read_bytes()

    again = plan_queries(GridAStarPlanner(CostmapSource(costdir)), qs, out, progress=False)
    assert (again.planned, again.skipped, again.stale) == (0, 4, 0)
    assert again.status_counts == {"ok": 4}
    assert out.read_bytes() == bytes_first

    write_cost(costdir, "f2", value=3.0, wall=True)
    planner = GridAStarPlanner(CostmapSource(costdir))
    third = plan_queries(planner, qs, out, progress=False)
    assert (third.planned, third.skipped, third.stale) == (2, 2, 2)
    assert third.log["stale"] == 2 and third.log["kept"] == 2
    recs = read_predictions(out)  # raises on duplicated keys
    assert [(r.query_id, r.method) for r in recs] == ids
    by_id = {r.query_id: r for r in recs}
    for q in qs:
        assert by_id[q.query_id].producer["hash"] == planner.fingerprint(q)
    old_f1 = {json.loads(s)["query_id"]: s for s in bytes_first.decode().splitlines()}
    new_lines = {json.loads(s)["query_id"]: s for s in out.read_text().splitlines()}
    assert new_lines["F/f1/1"] == old_f1["F/f1/1"] and new_lines["F/f1/2"] == old_f1["F/f1/2"]
    assert new_lines["F/f2/1"] != old_f1["F/f2/1"]


def test_plan_queries_changed_settings_replan_everything(costdir: Path, tmp_path: Path):
    """Other PlanSettings make every record stale."""
    out = tmp_path / "pred.jsonl"
    qs = grid_queries()
    plan_queries(GridAStarPlanner(CostmapSource(costdir)), qs, out, progress=False)
    s = plan_queries(GridAStarPlanner(CostmapSource(costdir), PlanSettings(n_waypoints=8)), qs,
                     out, progress=False)
    assert (s.planned, s.skipped, s.stale) == (4, 0, 4)
    assert all(len(r.waypoints) == 8 for r in read_predictions(out))


def test_plan_queries_drop_unlisted(costdir: Path, tmp_path: Path):
    """drop_unlisted=True removes records of queries not given; False keeps them after."""
    out = tmp_path / "pred.jsonl"
    qs = grid_queries()
    plan_queries(GridAStarPlanner(CostmapSource(costdir)), qs, out, progress=False)

    subset = [qs[3], qs[2]]
    kept = plan_queries(GridAStarPlanner(CostmapSource(costdir)), subset, out, progress=False)
    assert (kept.planned, kept.skipped, kept.log["unlisted"]) == (0, 2, 0)
    assert [r.query_id for r in read_predictions(out)] == ["F/f2/2", "F/f2/1", "F/f1/1", "F/f1/2"]

    dropped = plan_queries(GridAStarPlanner(CostmapSource(costdir)), subset, out,
                           drop_unlisted=True, progress=False)
    assert (dropped.planned, dropped.skipped, dropped.log["unlisted"]) == (0, 2, 2)
    assert [r.query_id for r in read_predictions(out)] == ["F/f2/2", "F/f2/1"]


def test_plan_queries_missing_cost_map_is_a_failed_record(costdir: Path, tmp_path: Path):
    """A frame without a cost map gets a failed record that says so (and resumes as such)."""
    out = tmp_path / "pred.jsonl"
    q = query("nomap")
    s = plan_queries(GridAStarPlanner(CostmapSource(costdir)), [q], out, progress=False)
    assert s.status_counts == {"failed": 1}
    (r,) = read_predictions(out)
    assert r.status == "failed" and "nomap" in (r.reason or "")
    write_cost(costdir, "nomap")
    s = plan_queries(GridAStarPlanner(CostmapSource(costdir)), [q], out, progress=False)
    assert (s.planned, s.stale) == (1, 1) and s.status_counts == {"ok": 1}


# ------------------------------------------------------------------ VLM sampler

class StubBackend:
    """The attributes VlmSampler reads (a test double of vlm.backends.Backend); never called."""

    def __init__(self, model_id: str = "stub-vlm", adapter_hash: str | None = None,
                 image_factor: int | None = 28) -> None:
        self.model_id, self.adapter_hash, self.image_factor = model_id, adapter_hash, image_factor

    def generate(self, requests):
        return [GenerationResult(("[]",) * r.params.n, 0.0) for r in requests]


def image(path: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    return write_rgb(path, rng.integers(0, 255, size=(36, 64, 3), dtype=np.uint8))


def fp_vlm(img: Path | None, config: SamplerConfig | None = None,
           backend: StubBackend | None = None) -> str:
    return VlmSampler(backend or StubBackend(), config).fingerprint(query(image=img))


def test_vlm_fingerprint_follows_the_image_file(tmp_path: Path):
    """Same file content: same fingerprint; other content, no file or no image: another one."""
    img = image(tmp_path / "a.png")
    base = fp_vlm(img)
    assert fp_vlm(img) == base
    copy = tmp_path / "copy.png"
    copy.write_bytes(img.read_bytes())
    assert fp_vlm(copy) == base  # the content counts, not the path
    image(img, seed=1)
    changed = fp_vlm(img)
    assert changed != base
    assert len({base, changed, fp_vlm(tmp_path / "missing.png"), fp_vlm(None)}) == 4


def test_vlm_fingerprint_follows_sampler_config_and_model(tmp_path: Path):
    """Prompt version, temperature, convention, model id and adapter all enter the fingerprint."""
    img = image(tmp_path / "a.png")
    base = fp_vlm(img)
    assert fp_vlm(img, SamplerConfig()) == base
    others = [fp_vlm(img, SamplerConfig(prompt_version="v-test")),
              fp_vlm(img, SamplerConfig(temperature=0.9)),
              fp_vlm(img, SamplerConfig(convention="norm1000")),
              fp_vlm(img, SamplerConfig(n=8)),
              fp_vlm(img, SamplerConfig(system_prompt="be brief")),
              fp_vlm(img, backend=StubBackend(model_id="other-vlm")),
              fp_vlm(img, backend=StubBackend(adapter_hash="lora1"))]
    assert base not in others and len(set(others)) == len(others)


def test_vlm_sampler_is_a_planner(tmp_path: Path):
    """VlmSampler satisfies the protocol and its name is the configured family."""
    s = VlmSampler(StubBackend(), SamplerConfig(name="qwen2.5-vl"))
    assert isinstance(s, Planner) and s.name == "qwen2.5-vl"
    img = image(tmp_path / "a.png")
    assert s.fingerprint(query(image=img)) == s.fingerprint(query("f9", 3, image=img))

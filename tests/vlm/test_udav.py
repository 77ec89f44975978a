"""The UDAV controller over a scripted sampler: decisions, fallbacks, sweeps, resume."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planning.protocol import SampleAttempt, SampleBatch, UncertainRegion
from scenes.errors import ConfigError
from scenes.records import read_predictions
from tests.vlm.fakes import FakeSampler, line, make_query
from vlm.consensus import CHI2_2_095
from vlm.runner import plan_queries, records_for
from vlm.udav import UdavConfig, final_for_tau, run_udav_batch, udav_query

# ----------------------------------------------------------------------------- known answers
#: -2 ln 0.05: the chi-square quantile of 2 degrees of freedom at 0.95 (closed form).
CHI2 = -2.0 * math.log(0.05)


def _offsets(ys: list[float], n: int = 5) -> np.ndarray:
    """A straight 5-waypoint path from (0, 0) to (100, 0), pushed off in y by ``ys``."""
    return np.column_stack([np.linspace(0.0, 100.0, n), np.asarray(ys, float)])


#: K = 4 hand-made initial samples; listed in this order the medoid is the third (the straight
#: line): mean D_T to the others 4.4 / 3 against 6.8 / 3, 8.4 / 3, 6.8 / 3.
INITIAL = np.stack([_offsets([0, 0, 6, 0, 0]), _offsets([0, 10, 0, 0, 0]), _offsets([0, 0, 0, 0, 0]),
                    _offsets([0, 0, -6, 0, 0])])
#: K_ref = 3 reconsidered samples; the medoid is the middle one (y = 2 on waypoints 1, 2),
#: the only one that says "shift".
RECONSIDERED = np.stack([_offsets([0, 4, 4, 0, 0]), _offsets([0, 2, 2, 0, 0]), _offsets([0, 0, 0, 0, 0])])


class Scripted:
    """A sampler that returns given samples (x scaled by ``||t - s|| / 100``), counting calls."""

    name = "hand"

    def __init__(self, initial: dict[str, np.ndarray], reconsidered: dict[str, np.ndarray]) -> None:
        self.initial, self.reconsidered = initial, reconsidered
        self.sample_calls: list[str] = []
        self.reconsider_calls: list[tuple[str, UncertainRegion, SampleBatch]] = []

    def fingerprint(self, query) -> str:
        return query.query_id

    @staticmethod
    def _batch(query, xy: np.ndarray, decisions: list[str | None]) -> SampleBatch:
        scale = float(np.linalg.norm(query.target_xy - query.start_xy)) / 100.0
        xy = xy * [scale, 1.0] + query.start_xy
        return SampleBatch(tuple(SampleAttempt("ok", None, x, decision=d) for x, d in zip(xy, decisions, strict=True)),
                           1.0, 0)

    def sample(self, query, k, seed) -> SampleBatch:
        self.sample_calls.append(query.query_id)
        xy = self.initial[query.query_id]
        assert k == len(xy)
        return self._batch(query, xy, [None] * k)

    def reconsider(self, query, k, seed, region, previous) -> SampleBatch:
        self.reconsider_calls.append((query.query_id, region, previous))
        assert k == len(RECONSIDERED)
        return self._batch(query, RECONSIDERED, ["keep", "shift", "keep"])


def test_udav_on_hand_made_samples_gives_the_hand_computed_answers():
    """Medoid, u_i, u_max, the region, which queries are reconsidered at which tau, and the
    final path (Eq. initial_medoid, normalized_uncertainty, selective_replanning), all worked
    out by hand for three queries: q1 (||t - s|| = 100), q2 (the same spread over 200 px:
    half the uncertainty) and q3 (four identical samples)."""
    q1 = make_query(1, start=(0.0, 0.0), target=(100.0, 0.0))
    q2 = make_query(2, start=(0.0, 0.0), target=(200.0, 0.0))
    q3 = make_query(3, start=(0.0, 0.0), target=(100.0, 0.0))
    sampler = Scripted({q1.query_id: INITIAL, q2.query_id: INITIAL, q3.query_id: np.stack([INITIAL[2]] * 4)},
                       {})
    cfg = UdavConfig(k=4, k_ref=3, n=5, taus=(0.06, 0.12, 0.13))
    o1, o2, o3 = run_udav_batch(sampler, [q1, q2, q3], cfg)

    # waypoint 1: y = 0, 10, 0, 0 (var 25); waypoint 2: y = 6, 0, 0, -6 (var 24); x never varies
    u1 = [0.0, math.sqrt(CHI2 * 25) / 100, math.sqrt(CHI2 * 24) / 100, 0.0, 0.0]  # 0.1224, 0.1199
    np.testing.assert_allclose(o1.initial.u, u1, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(o2.initial.u, np.divide(u1, 2), rtol=1e-12, atol=1e-15)  # 0.0612, 0.0600
    np.testing.assert_array_equal(o3.initial.u, np.zeros(5))
    assert o1.initial.u_max == pytest.approx(u1[1], rel=1e-12) and o3.initial.u_max == 0.0
    assert (o1.initial.medoid, o2.initial.medoid, o3.initial.medoid) == (2, 2, 0)  # a tie: the lowest index
    for o in (o1, o2, o3):
        np.testing.assert_allclose(o.initial.medoid_xy, _offsets([0] * 5) * [o.query.target_xy[0] / 100, 1])

    # one pass: q1 and q2 are above the smallest tau, q3 never; the region is the one at 0.06
    assert sampler.sample_calls == [q1.query_id, q2.query_id, q3.query_id]
    assert [c[0] for c in sampler.reconsider_calls] == [q1.query_id, q2.query_id]
    (_, r1, prev1), (_, r2, _) = sampler.reconsider_calls
    assert (r1.first, r1.last, r1.peak) == (1, 2, 1) and r1.u_peak == pytest.approx(u1[1], rel=1e-12)
    assert r1.box_xyxy == (25.0, -6.0, 50.0, 10.0)  # all samples' waypoints 1..2
    assert (r2.first, r2.last, r2.peak) == (1, 1, 1)  # 0.0600 is not above 0.06
    assert r2.box_xyxy == (50.0, 0.0, 50.0, 10.0)
    assert prev1.meta["medoid_index"] == 2 and prev1.meta["u"] == pytest.approx(u1)
    assert o3.reconsidered is None and o1.region_tau == 0.06

    # which queries are reconsidered at each tau, and the final path (W_ref's medoid or W_med)
    w_ref = _offsets([0, 2, 2, 0, 0])
    expect = {0.06: (True, True, False), 0.12: (True, False, False), 0.13: (False, False, False)}
    for tau, triggered in expect.items():
        for o, trig in zip((o1, o2, o3), triggered, strict=True):
            c = final_for_tau(o, tau)
            scale = [o.query.target_xy[0] / 100, 1]
            assert c.triggered == trig, (o.query.query_id, tau)
            if trig:
                assert c.stage == "reconsidered" and c.decision == "shift"
                np.testing.assert_allclose(c.xy, w_ref * scale)
            else:
                assert c.stage == "initial" and c.decision is None
                np.testing.assert_allclose(c.xy, INITIAL[2] * scale)

    # the runner's records carry the same answers
    recs = records_for("udav", Scripted({q1.query_id: INITIAL}, {}), cfg, [q1])[0]
    assert [r.method for r in recs] == ["hand_medoid_k4", "hand_udav_tau0.06", "hand_udav_tau0.12",
                                        "hand_udav_tau0.13"]
    medoid, lo, mid, hi = recs
    np.testing.assert_allclose(medoid.waypoints, INITIAL[2])
    assert medoid.u_max == pytest.approx(u1[1], rel=1e-12) and medoid.extra["initial"]["medoid_index"] == 2
    for r in (lo, mid):
        np.testing.assert_allclose(r.waypoints, w_ref)
        assert r.decision == "shift" and r.extra["reconsidered"] and r.extra["reconsideration"]["medoid_index"] == 1
        assert r.extra["u"] == pytest.approx(u1) and r.extra["region"]["first"] == 1
        assert r.latency_s == pytest.approx(2.0)  # both stages
    np.testing.assert_allclose(hi.waypoints, INITIAL[2])
    assert not hi.extra["reconsidered"] and hi.extra["region"] is None and hi.latency_s == pytest.approx(1.0)


def test_identical_samples_are_never_reconsidered():
    q = make_query()
    s = FakeSampler(sigma={q.query_id: 0.0})
    out = udav_query(s, q, UdavConfig(taus=(0.0,)))
    assert out.initial.u_max == 0.0
    assert s.reconsider_calls == []
    choice = final_for_tau(out, 0.0)
    assert choice.stage == "initial" and not choice.triggered
    np.testing.assert_allclose(choice.xy, line(q))


def test_noisy_query_is_reconsidered_and_final_is_the_ref_medoid():
    q = make_query()  # ||t - s|| = 100
    sigma = 10.0      # u ~ sqrt(5.99 * 100) / 100 ~ 0.24
    s = FakeSampler(sigma={q.query_id: sigma}, sigma_ref={q.query_id: 0.0}, offset_ref=(0.0, 3.0))
    cfg = UdavConfig(k=5, k_ref=5, taus=(0.05,))
    out = udav_query(s, q, cfg)
    assert out.initial.u_max > 0.05
    assert len(s.reconsider_calls) == 1
    region = s.reconsider_calls[0][1]
    assert 1 <= region.first <= region.peak <= region.last <= 14
    assert out.initial.u[region.peak] == pytest.approx(out.initial.u_max)
    choice = final_for_tau(out, 0.05)
    assert choice.stage == "reconsidered" and choice.decision == "shift"
    expect = line(q) + [0.0, 3.0]
    expect[0], expect[-1] = q.start_xy, q.target_xy
    np.testing.assert_allclose(choice.xy, expect)
    # the medoid at a tau above u_max is the initial one
    assert final_for_tau(out, 10.0).stage == "initial"


def test_u_max_matches_the_equation_on_a_known_set():
    q = make_query()
    s = FakeSampler(sigma={q.query_id: 4.0})
    out = udav_query(s, q, UdavConfig(k=5, taus=(100.0,)))
    samples = out.initial.samples
    cov = np.cov(samples[:, 7, :].T, ddof=1)
    u7 = math.sqrt(CHI2_2_095 * np.linalg.eigvalsh(cov)[-1]) / 100.0
    assert out.initial.u[7] == pytest.approx(u7)


def test_threshold_sweep_costs_one_pass():
    qs = [make_query(i) for i in range(6)]
    sig = {q.query_id: float(i) * 3.0 for i, q in enumerate(qs)}  # 0, 3, ..., 15 px
    s = FakeSampler(sigma=sig, sigma_ref={q.query_id: 1.0 for q in qs})
    taus = (0.05, 0.1, 0.2, 0.4)
    outs = run_udav_batch(s, qs, UdavConfig(taus=taus))
    assert len(s.sample_calls) == 6
    above = [o for o in outs if o.initial.u_max > min(taus)]
    assert len(s.reconsider_calls) == len(above) > 0
    for tau in taus:
        for o in outs:
            c = final_for_tau(o, tau)
            assert c.triggered == (o.initial.u_max > tau)
    # the same tau alone gives the same result as inside the sweep
    s2 = FakeSampler(sigma=sig, sigma_ref={q.query_id: 1.0 for q in qs})
    alone = run_udav_batch(s2, qs, UdavConfig(taus=(0.05,)))
    for a, b in zip(alone, outs, strict=True):
        ca, cb = final_for_tau(a, 0.05), final_for_tau(b, 0.05)
        np.testing.assert_array_equal(ca.xy, cb.xy)


def test_fewer_than_two_valid_is_maximally_uncertain():
    q = make_query()
    s = FakeSampler(sigma={q.query_id: 5.0}, n_invalid={q.query_id: 4})
    cfg = UdavConfig(k=5, taus=(1000.0,))
    out = udav_query(s, q, cfg)
    assert out.initial.u_max == math.inf and out.initial.u is None
    assert "fewer_than_2_valid" in out.initial.notes
    assert len(s.reconsider_calls) == 1
    region = s.reconsider_calls[0][1]
    assert (region.first, region.last) == (1, 14) and region.u_peak == math.inf
    recs = records_for("udav", FakeSampler(sigma={q.query_id: 5.0}, n_invalid={q.query_id: 4}), cfg, [q])[0]
    medoid, udav = recs
    assert medoid.ok and medoid.u_max == math.inf
    assert udav.ok and udav.extra["stage"] == "reconsidered" and udav.extra["reconsidered"]


def test_all_reconsidered_invalid_falls_back_to_the_initial_medoid():
    q = make_query()
    s = FakeSampler(sigma={q.query_id: 10.0}, n_invalid_ref={q.query_id: 5})
    cfg = UdavConfig(taus=(0.01,))
    (medoid, udav), = records_for("udav", s, cfg, [q])
    assert udav.ok and udav.extra["stage"] == "fallback_initial"
    assert udav.extra["fallback"] == "all_reconsidered_invalid"
    np.testing.assert_array_equal(udav.waypoints, medoid.waypoints)
    assert udav.extra["reconsideration"]["sample_reasons"] == ["wrong_count"] * 5


def test_no_valid_samples_anywhere_is_invalid_with_reasons():
    q = make_query()
    s = FakeSampler(n_invalid={q.query_id: 5}, n_invalid_ref={q.query_id: 5})
    (medoid, udav), = records_for("udav", s, UdavConfig(taus=(0.6,)), [q])
    assert not medoid.ok and medoid.reason.startswith("no_valid_samples")
    assert not udav.ok and "wrong_count x5" in udav.reason and udav.waypoints is None


def test_invalid_initial_but_valid_reconsideration_is_used():
    q = make_query()
    s = FakeSampler(n_invalid={q.query_id: 5}, sigma_ref={q.query_id: 2.0})
    (medoid, udav), = records_for("udav", s, UdavConfig(taus=(0.6,)), [q])
    assert not medoid.ok
    assert udav.ok and udav.extra["stage"] == "reconsidered"


def test_record_keeps_everything_and_round_trips(tmp_path):
    q = make_query()
    s = FakeSampler(sigma={q.query_id: 10.0}, sigma_ref={q.query_id: 1.0})
    cfg = UdavConfig(taus=(0.05, 5.0))
    recs = records_for("udav", s, cfg, [q])[0]
    assert [r.method for r in recs] == ["fake_medoid_k5", "fake_udav_tau0.05", "fake_udav_tau5.00"]
    low, high = recs[1], recs[2]
    assert len(low.samples) == 5 and low.u_max == recs[0].u_max
    assert low.extra["region"]["first"] <= low.extra["region"]["peak"]
    assert len(low.extra["reconsideration"]["samples"]) == 5
    assert low.latency_s == pytest.approx(1.0) and high.latency_s == pytest.approx(0.5)
    assert low.extra["tokens"]["completion"] == 200 and high.extra["tokens"]["completion"] == 100
    assert high.extra["region"] is None and high.extra["stage"] == "initial"
    from scenes.records import write_predictions

    write_predictions(tmp_path / "p.jsonl", recs)
    back = read_predictions(tmp_path / "p.jsonl")
    assert [r.method for r in back] == [r.method for r in recs]
    np.testing.assert_allclose(back[1].waypoints, low.waypoints)
    assert back[1].extra["u"] == pytest.approx(low.extra["u"])


def test_deterministic_mode_needs_greedy():
    q = make_query()
    (rec,), = records_for("deterministic", FakeSampler(), UdavConfig(), [q])
    assert rec.method == "fake_det" and rec.ok

    class NoGreedy:
        name = "ng"

        def sample(self, query, k, seed): ...

        def reconsider(self, query, k, seed, region, previous): ...

    with pytest.raises(ConfigError):
        records_for("deterministic", NoGreedy(), UdavConfig(), [q])  # type: ignore[arg-type]


def test_killed_run_resumes_without_repeating_finished_queries(tmp_path):
    qs = [make_query(i) for i in range(5)]
    sig = {q.query_id: 10.0 for q in qs}
    cfg = UdavConfig(taus=(0.01,), batch_size=1)
    out = tmp_path / "pred.jsonl"
    first = FakeSampler(sigma=sig, sigma_ref=sig, fail_after=5)  # dies in the 3rd query
    with pytest.raises(KeyboardInterrupt):
        plan_queries(first, qs, out, mode="udav", cfg=cfg, progress=False)
    done = {r.query_id for r in read_predictions(out)}
    assert done == {qs[0].query_id, qs[1].query_id}
    second = FakeSampler(sigma=sig, sigma_ref=sig)
    summary = plan_queries(second, qs, out, mode="udav", cfg=cfg, progress=False)
    assert second.sample_calls == [q.query_id for q in qs[2:]]
    assert summary.n_skipped == 2 and summary.n_records == 6
    recs = read_predictions(out)
    assert len(recs) == 10  # 5 queries x (medoid + 1 tau), no duplicates
    third = FakeSampler(sigma=sig, sigma_ref=sig)
    plan_queries(third, qs, out, mode="udav", cfg=cfg, progress=False)
    assert third.sample_calls == [] and third.reconsider_calls == []


def test_truncated_last_line_is_dropped_on_resume(tmp_path):
    qs = [make_query(i) for i in range(2)]
    out = tmp_path / "pred.jsonl"
    cfg = UdavConfig(taus=(0.6,))
    plan_queries(FakeSampler(), qs[:1], out, mode="medoid", cfg=cfg, progress=False)
    with out.open("a") as fh:
        fh.write('{"query_id": "F/frame001/1", "meth')
    plan_queries(FakeSampler(), qs, out, mode="medoid", cfg=cfg, progress=False)
    assert [r.query_id for r in read_predictions(out)] == [q.query_id for q in qs]


def test_config_validation():
    with pytest.raises(ConfigError):
        UdavConfig(k=0)
    with pytest.raises(ConfigError):
        UdavConfig(taus=())
    with pytest.raises(ConfigError):
        plan_queries(FakeSampler(), [], "x.jsonl", mode="fast")  # type: ignore[arg-type]


def _without_timings(path):
    return [{k: v for k, v in r.to_json().items() if k not in ("latency_s", "latencies_s")}
            for r in read_predictions(path)]


def test_changed_configuration_replaces_stale_records_and_never_mixes(tmp_path):
    qs = [make_query(i) for i in range(2)]
    out = tmp_path / "pred.jsonl"
    plan_queries(FakeSampler(), qs, out, mode="udav", cfg=UdavConfig(taus=(0.6,)), progress=False)
    before = {(r.query_id, r.method): r.producer["hash"] for r in read_predictions(out)}
    # a different seed changes every result: the old records are stale, dropped and redone
    again = FakeSampler()
    summary = plan_queries(again, qs, out, mode="udav", cfg=UdavConfig(taus=(0.6,), seed=1), progress=False)
    assert summary.n_stale == 4 and summary.n_records == 4
    assert again.sample_calls == [q.query_id for q in qs]
    after = read_predictions(out)
    assert len(after) == 4 and all(r.producer["seed"] == 1 for r in after)
    assert all(before[(r.query_id, r.method)] != r.producer["hash"] for r in after)
    fresh = tmp_path / "fresh.jsonl"
    plan_queries(FakeSampler(), qs, fresh, mode="udav", cfg=UdavConfig(taus=(0.6,), seed=1), progress=False)
    assert _without_timings(out) == _without_timings(fresh)  # equal to a run of the new config alone
    # a changed sampler (its fingerprint) makes only the affected query's records stale
    sig = FakeSampler(sigma={qs[1].query_id: 3.0})
    summary = plan_queries(sig, qs, out, mode="udav", cfg=UdavConfig(taus=(0.6,), seed=1), progress=False)
    assert summary.n_stale == 2 and sig.sample_calls == [qs[1].query_id]
    # a new tau added to the sweep keeps the old records and adds the new method only
    plan_queries(FakeSampler(), qs, out, mode="udav", cfg=UdavConfig(taus=(0.6, 0.8)), progress=False)
    methods = sorted({r.method for r in read_predictions(out)})
    assert methods == ["fake_medoid_k5", "fake_udav_tau0.60", "fake_udav_tau0.80"]


def test_taus_with_more_than_two_decimals_are_refused():
    with pytest.raises(ConfigError, match="two decimals"):
        UdavConfig(taus=(0.025,))


def test_k10_consensus_baseline_and_sweep_records_feed_tune():
    from vlm.tune import choose_tau, sweep_from_records

    qs = [make_query(i) for i in range(4)]
    sig = {q.query_id: 2.0 + 4 * i for i, q in enumerate(qs)}
    (k10,), = records_for("medoid", FakeSampler(sigma=sig), UdavConfig(k=10), qs[:1])
    assert k10.method == "fake_medoid_k10" and len(k10.samples) == 10
    recs = [r for rs in records_for("udav", FakeSampler(sigma=sig, sigma_ref=sig),
                                    UdavConfig(taus=(0.05, 0.5)), qs) for r in rs]
    sweep = sweep_from_records(recs, family="fake")
    assert sorted(sweep) == [0.05, 0.5] and set(sweep[0.5]) == {q.query_id for q in qs}
    refs = {q.query_id: line(q) for q in qs}
    choice = choose_tau(sweep, refs, [q.query_id for q in qs[:2]], [q.query_id for q in qs[2:]])
    assert choice.tau in (0.05, 0.5) and choice.n_test == 2

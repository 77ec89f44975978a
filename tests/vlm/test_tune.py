"""Choosing tau on validation queries and reporting test results at it."""

from __future__ import annotations

import numpy as np
import pytest

from scenes.errors import ConfigError
from vlm.tune import ade, choose_tau, leave_one_flight_out, score_at


def _ref():
    return np.column_stack([np.linspace(0, 150, 16), np.zeros(16)])


def test_ade_known_answer():
    r = _ref()
    assert ade(r, r) == 0.0
    assert ade(r + [0, 4], r) == pytest.approx(4.0)
    # resampling: a 2-point straight path equals the 16-point one
    assert ade(np.array([[0, 0], [150, 0]]), r) == pytest.approx(0.0, abs=1e-9)


def test_choose_tau_uses_validation_only():
    r = _ref()
    refs = {f"F/{i}/1": r for i in range(6)}
    val, test = ["F/0/1", "F/1/1", "F/2/1"], ["F/3/1", "F/4/1", "F/5/1"]
    # tau 0.5 is best on validation, tau 1.0 is best on test: the choice must be 0.5
    sweep = {0.5: {**{q: r + [0, 1] for q in val}, **{q: r + [0, 9] for q in test}},
             1.0: {**{q: r + [0, 5] for q in val}, **{q: r + [0, 2] for q in test}}}
    c = choose_tau(sweep, refs, val, test, objective="mean")
    assert c.tau == 0.5 and c.val_score == pytest.approx(1.0) and c.test_score == pytest.approx(9.0)
    assert c.test_scores[1.0] == pytest.approx(2.0)


def test_p90_objective_and_invalid_policy():
    r = _ref()
    refs = {f"F/{i}/1": r for i in range(10)}
    ids = list(refs)
    paths = {q: r + [0, i] for i, q in enumerate(ids)}
    v, n, bad = score_at(paths, refs, ids, "p90")
    assert v == pytest.approx(np.percentile(np.arange(10.0), 90)) and n == 10 and bad == 0
    paths[ids[0]] = None
    v, n, bad = score_at(paths, refs, ids, "mean", invalid="straight")
    assert bad == 1 and n == 10 and v == pytest.approx(np.mean(np.arange(1.0, 10.0)) * 0.9)
    v, n, bad = score_at(paths, refs, ids, "mean", invalid="exclude")
    assert n == 9 and v == pytest.approx(5.0)


def test_ties_prefer_the_larger_tau_and_lofo():
    r = _ref()
    refs = {"A/1/1": r, "A/2/1": r, "B/1/1": r}
    same = {q: r + [0, 3] for q in refs}
    sweep = {0.3: same, 0.9: same}
    assert choose_tau(sweep, refs, ["A/1/1"], ["B/1/1"]).tau == 0.9
    res = leave_one_flight_out(sweep, refs, {q: q.split("/")[0] for q in refs})
    assert [c.held_out for c in res] == ["A", "B"] and all(c.n_test >= 1 for c in res)
    with pytest.raises(ConfigError):
        leave_one_flight_out(sweep, refs, {q: "A" for q in refs})

"""Choose the UDAV threshold tau on validation queries, then report test results at it.

The paper picks tau = 0.6 from the test sweep and names this a limitation; here tau is
chosen on a validation split (or leave-one-flight-out) for a stated objective -- mean
or P90 ADE -- and the held-out queries are scored once at the chosen tau.

``vlm`` must not import ``eval``: the score is a callable parameter, defaulting to the
small :func:`ade` below (arc-length resampling of both paths to 16 points, mean
Euclidean distance; the same definition as the paper's ADE).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scenes.errors import ConfigError
from scenes.methods import MethodKind, try_parse
from scenes.records import PredictionRecord
from scenes.trajectory import resample_polyline

Objective = Literal["mean", "p90"]
InvalidPolicy = Literal["straight", "exclude"]
ScoreFn = Callable[[NDArray[np.float64], NDArray[np.float64]], float]
#: {tau: {query_id: (N, 2) final path or None when invalid}}
Sweep = Mapping[float, Mapping[str, NDArray[np.float64] | None]]


def ade(pred: ArrayLike, ref: ArrayLike, m: int = 16) -> float:
    """Average displacement error (px) after resampling both paths to ``m`` points by arc length."""
    a = resample_polyline(np.asarray(pred, dtype=np.float64), m)
    b = resample_polyline(np.asarray(ref, dtype=np.float64), m)
    return float(np.mean(np.linalg.norm(a - b, axis=1)))


def sweep_from_records(records: Iterable[PredictionRecord], family: str = "qwen"
                       ) -> dict[float, dict[str, NDArray[np.float64] | None]]:
    """Group the UDAV records of ``family`` (methods ``<family>_udav_tau<t>``, parsed by
    :mod:`scenes.methods`) into a sweep {tau: {query_id: path or None when invalid}}."""
    out: dict[float, dict[str, NDArray[np.float64] | None]] = {}
    for r in records:
        m = try_parse(r.method)
        if m is None or m.kind is not MethodKind.UDAV or m.family != family:
            continue
        assert m.tau is not None
        out.setdefault(m.tau, {})[r.query_id] = r.waypoints if r.ok else None
    return out


def _objective(values: Sequence[float], objective: Objective) -> float:
    if not values:
        return float("nan")
    if objective == "mean":
        return float(np.mean(values))
    if objective == "p90":
        return float(np.percentile(values, 90))
    raise ConfigError(f"objective {objective!r} is not 'mean' or 'p90'.", key="objective")


def score_at(paths: Mapping[str, NDArray[np.float64] | None], refs: Mapping[str, ArrayLike],
             ids: Iterable[str], objective: Objective = "mean", score_fn: ScoreFn = ade,
             invalid: InvalidPolicy = "straight") -> tuple[float, int, int]:
    """(objective value, queries scored, invalid predictions) over ``ids``.

    An invalid (or missing) prediction is replaced by the straight line between the
    reference's endpoints (``invalid="straight"``) or left out (``"exclude"``).
    """
    vals: list[float] = []
    n_invalid = 0
    for qid in ids:
        ref = np.asarray(refs[qid], dtype=np.float64)
        pred = paths.get(qid)
        if pred is None:
            n_invalid += 1
            if invalid == "exclude":
                continue
            pred = np.vstack([ref[0], ref[-1]])
        vals.append(score_fn(np.asarray(pred, dtype=np.float64), ref))
    return _objective(vals, objective), len(vals), n_invalid


@dataclass(frozen=True)
class TauChoice:
    """The tau chosen on validation queries and the held-out result at it."""

    tau: float
    objective: str
    val_score: float
    test_score: float
    n_val: int
    n_test: int
    val_scores: dict[float, float] = field(default_factory=dict)
    test_scores: dict[float, float] = field(default_factory=dict)  # for reference, never for choosing
    held_out: str | None = None


def choose_tau(sweep: Sweep, refs: Mapping[str, ArrayLike], val_ids: Sequence[str],
               test_ids: Sequence[str], *, objective: Objective = "mean", score_fn: ScoreFn = ade,
               invalid: InvalidPolicy = "straight", held_out: str | None = None) -> TauChoice:
    """Pick the tau minimising the objective on ``val_ids``; report it on ``test_ids``.

    Ties go to the larger tau (fewer reconsiderations, less compute).
    """
    if not sweep:
        raise ConfigError("the sweep is empty: run `udav plan vlm --mode udav --taus ...` first.",
                          key="taus")
    if not val_ids:
        raise ConfigError("no validation queries to choose tau on.", key="val",
                          fix="assign a validation split, or use leave-one-flight-out")
    taus = sorted(sweep)
    val = {t: score_at(sweep[t], refs, val_ids, objective, score_fn, invalid)[0] for t in taus}
    test = {t: score_at(sweep[t], refs, test_ids, objective, score_fn, invalid)[0] for t in taus}
    best = min(val.values())
    tau = max(t for t in taus if val[t] <= best + 1e-12 * max(1.0, abs(best)))
    return TauChoice(tau, objective, val[tau], test[tau], len(val_ids), len(test_ids), val, test,
                     held_out)


def leave_one_flight_out(sweep: Sweep, refs: Mapping[str, ArrayLike], flight_of: Mapping[str, str],
                         *, objective: Objective = "mean", score_fn: ScoreFn = ade,
                         invalid: InvalidPolicy = "straight") -> list[TauChoice]:
    """For each flight: choose tau on all other flights' queries, score the held-out flight."""
    flights = sorted(set(flight_of.values()))
    if len(flights) < 2:
        raise ConfigError(f"leave-one-flight-out needs >= 2 flights, got {flights}.", key="flights")
    out = []
    for f in flights:
        test = sorted(q for q, fl in flight_of.items() if fl == f)
        val = sorted(q for q, fl in flight_of.items() if fl != f)
        out.append(choose_tau(sweep, refs, val, test, objective=objective, score_fn=score_fn,
                              invalid=invalid, held_out=f))
    return out

"""Benchmark: closed-loop execution of 100 queries x 4 methods, on 1 and 2 cores, in one run.

A demo-sized world (``meadow``, 72 frames of 960x540 at 2 fps, a planning frame every
second frame: 110 PathGuide queries, of which the first 100 are used) is generated once;
the four methods of ``udav bench closedloop`` (human PathGuide, A*, the classical medoid
and classical UDAV, on the true classes with blurred edges) plan it; then the 400 paths are
executed open loop (:mod:`synthetic.closed_loop`, the world's own controller at 20 control
ticks a second), in one process and split over two. The planning is not timed: it is the
planners' cost, not the executor's. A replanning pass over the first 20 queries (every 5 s,
the same methods on the current view) is timed too, to show what replanning costs.

The peer, in the same run, is the simulated time itself: the real-time factor (seconds of
UGV driving simulated per wall second) says how much faster than the robot the loop runs.

Run: ``.venv/bin/python benchmarks/closed_loop.py``; writes ``benchmarks/results/closed_loop.json``
and ``.md``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

RESULTS = Path(__file__).resolve().parent / "results"
N_QUERIES = 100
N_REPLAN = 20


def _setup(root: Path):  # noqa: ANN202
    """The bench's four methods planned on the world at ``root`` (:func:`world_job`)."""
    from pipeline.closed_loop_bench import BenchSettings, world_job

    job = world_job(root, BenchSettings(n_frames=72, annotate_every=2, lookahead_s=14.0), root / "unused.jsonl")
    return job.world, job.inputs, job.methods, job.queries


def _execute(root: str, lo: int, hi: int, mode: str) -> tuple[float, float, list[str]]:
    """(wall s, simulated s, statuses) of queries[lo:hi] x the four methods."""
    from pipeline.closed_loop import ClosedLoopStage, execute_query

    world, inputs, methods, queries = _setup(Path(root))
    st = ClosedLoopStage(modes=(mode,))
    t0 = time.perf_counter()
    recs = []
    for q in queries[lo:hi]:
        recs += execute_query(world, q, (world.cfg.width, world.cfg.height), methods, (mode,), inputs, st)
    wall = time.perf_counter() - t0
    return wall, sum(r["metrics"]["duration_s"] for r in recs), [r["status"] for r in recs]


def main() -> int:
    from synthetic import SyntheticConfig, generate_flight

    RESULTS.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "meadow"
        t = time.perf_counter()
        generate_flight(root, SyntheticConfig(seed=5, n_frames=72, annotate_every=2, lookahead_s=14.0, name="meadow"))
        gen_s = time.perf_counter() - t
        one = _execute(str(root), 0, N_QUERIES, "open")
        with ProcessPoolExecutor(max_workers=2) as pool:
            t = time.perf_counter()
            halves = list(pool.map(_execute, [str(root)] * 2, [0, N_QUERIES // 2], [N_QUERIES // 2, N_QUERIES],
                                   ["open"] * 2))
            two_wall = time.perf_counter() - t  # includes each worker's world rebuild and planning
        two_exec = max(h[0] for h in halves)
        replan = _execute(str(root), 0, N_REPLAN, "replan")
    statuses = one[2]
    res = {
        "queries": N_QUERIES, "methods": 4, "executions": len(statuses), "generation_s": round(gen_s, 1),
        "open_1_core_s": round(one[0], 2), "open_2_cores_exec_s": round(two_exec, 2),
        "open_2_cores_wall_s_incl_setup": round(two_wall, 2), "simulated_s": round(one[1], 1),
        "real_time_factor_1_core": round(one[1] / one[0], 1),
        "reached_share": round(statuses.count("reached") / len(statuses), 3),
        "replan_queries": N_REPLAN, "replan_1_core_s": round(replan[0], 2),
        "replan_s_per_execution": round(replan[0] / len(replan[2]), 3),
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
    }
    (RESULTS / "closed_loop.json").write_text(json.dumps(res, indent=2) + "\n")
    md = ["| measure | value |", "| --- | ---: |"] + [f"| {k} | {v} |" for k, v in res.items()]
    (RESULTS / "closed_loop.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

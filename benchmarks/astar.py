"""Grid A* side by side: this toolkit's numba A*, pyastar2d and scikit-image MCP_Geometric.

Same seeded grids for all (8-connected, costs uniform in [1, 10], ~15% lethal cells,
start top-left, goal bottom-right, both forced traversable), in one process, the
planners interleaved per repetition so machine load hits them alike. Reports the
median wall time (of 5 runs; 3 at 4096^2), the path cost under the MCP_Geometric move
model (step * mean of the two cell costs), expansions, and the time ratio to pyastar2d.

Variants of ours: ``ours`` (exact, corner cutting allowed: the same graph as
MCP_Geometric, so its cost must equal MCP's), ``ours-nocut`` (the toolkit default: no
diagonal past a lethal cell; a smaller graph, so a higher optimal cost) and
``ours-w1.5`` (weighted A*, cost <= 1.5 x optimal). pyastar2d charges the destination
cell only and does not weight diagonals by sqrt(2); its path is re-costed under the
common model so the costs are comparable.

    .venv/bin/python benchmarks/astar.py                 # 512..4096, writes results/astar.{json,md}
    .venv/bin/python benchmarks/astar.py --sizes 512 1024 --reps 3
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from baselines.astar import path_cost, plan  # noqa: E402
from baselines.astar_batch import warmup  # noqa: E402
from scenes.io import write_json  # noqa: E402
from scenes.manifest import package_versions  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def make_grid(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cost = rng.uniform(1.0, 10.0, size=(n, n)).astype(np.float32)
    cost[rng.random((n, n)) < 0.15] = np.inf
    cost[0, 0] = cost[-1, -1] = 1.0
    return cost


class Clock:
    """Wall time (perf_counter) and this process's CPU time (process_time) of a block.

    On a loaded machine wall time also counts time slices given to other processes;
    CPU time does not, so both are reported."""

    def __enter__(self) -> Clock:
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.w0
        self.cpu = time.process_time() - self.c0


def run_ours(cost: np.ndarray, goal: tuple[int, int], **kw: Any
             ) -> tuple[Clock, float, int | None]:
    with Clock() as clk:
        res = plan(cost, (0, 0), goal, snap_radius=0, **kw)
    return clk, res.cost, res.expanded


def run_pyastar(cost: np.ndarray, goal: tuple[int, int]) -> tuple[Clock, float, int | None]:
    import pyastar2d

    with Clock() as clk:
        path = pyastar2d.astar_path(cost, (0, 0), goal, allow_diagonal=True)
    c = float("inf") if path is None else path_cost(cost, path)
    return clk, c, None


def run_mcp(cost: np.ndarray, goal: tuple[int, int]) -> tuple[Clock, float, int | None]:
    from skimage.graph import MCP_Geometric

    with Clock() as clk:
        mcp = MCP_Geometric(cost.astype(np.float64), fully_connected=True)
        cum, _ = mcp.find_costs([(0, 0)], [goal])
    return clk, float(cum[goal]), int(np.isfinite(cum).sum())


PLANNERS = {
    "ours": lambda c, g: run_ours(c, g, corner_cutting=True),
    "ours-nocut": lambda c, g: run_ours(c, g),
    "ours-w1.5": lambda c, g: run_ours(c, g, corner_cutting=True, weight=1.5),
    "pyastar2d": run_pyastar,
    "mcp_geometric": run_mcp,
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", type=int, default=[512, 1024, 2048, 4096])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--reps-4096", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    load0 = __import__("os").getloadavg()[0]
    t0 = time.perf_counter()
    warmup(np.float32)
    warmup(np.float32, None)
    plan(np.ones((3, 3), np.float32), (0, 0), (2, 2), corner_cutting=True, weight=1.5)
    compile_s = time.perf_counter() - t0
    rows: list[dict[str, Any]] = []
    for n in args.sizes:
        cost = make_grid(n, args.seed + n)
        goal = (n - 1, n - 1)
        reps = args.reps_4096 if n >= 4096 else args.reps
        walls: dict[str, list[float]] = {k: [] for k in PLANNERS}
        cpus: dict[str, list[float]] = {k: [] for k in PLANNERS}
        out: dict[str, tuple[float, int | None]] = {}
        for _ in range(reps):
            for name, fn in PLANNERS.items():
                clk, c, exp = fn(cost, goal)
                walls[name].append(clk.wall)
                cpus[name].append(clk.cpu)
                out[name] = (c, exp)
        py_w = statistics.median(walls["pyastar2d"])
        py_c = statistics.median(cpus["pyastar2d"])
        mcp_cost = out["mcp_geometric"][0]
        for name in PLANNERS:
            w, cp = statistics.median(walls[name]), statistics.median(cpus[name])
            c, exp = out[name]
            rows.append({"size": n, "planner": name, "median_wall_s": w, "median_cpu_s": cp,
                         "wall_s": walls[name], "cpu_s": cpus[name], "cost": c,
                         "cost_rel_mcp": c / mcp_cost - 1.0, "expansions": exp,
                         "ratio_to_pyastar2d_wall": w / py_w, "ratio_to_pyastar2d_cpu": cp / py_c,
                         "reps": reps})
            print(f"{n:>5} {name:<14} wall {w:7.3f} s (x{w / py_w:4.2f})  cpu {cp:7.3f} s "
                  f"(x{cp / py_c:4.2f})  cost {c:11.3f} ({100 * (c / mcp_cost - 1):+.4f}% vs MCP)"
                  f"  expansions {exp}", flush=True)
    meta = {"benchmark": "astar", "load_avg_1min_start": load0, "grid": "uniform [1, 10] float32, 15% inf, corner to corner, "
            "8-connected", "seed": args.seed, "numba_compile_or_cache_load_s": compile_s,
            "versions": package_versions(), "cpu_count": __import__("os").cpu_count(),
            "load_avg_1min": __import__("os").getloadavg()[0]}
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "astar.json", {"meta": meta, "rows": rows})
    lines = ["# Grid A* benchmark", "",
             f"{meta['grid']}; median of {args.reps} runs ({args.reps_4096} at 4096^2); "
             f"one process, planners interleaved; {meta['cpu_count']} CPU cores "
             f"(1-min load average {load0:.1f} at the start, {meta['load_avg_1min']:.1f} at the end: "
             "other jobs shared the cores, so CPU time is the fairer comparison).", "",
             "| size | planner | median wall s | wall ratio to pyastar2d | median CPU s | "
             "CPU ratio to pyastar2d | cost | vs MCP cost | expansions |",
             "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        exp = "" if r["expansions"] is None else f"{r['expansions']:,}"
        lines.append(f"| {r['size']} | {r['planner']} | {r['median_wall_s']:.3f} | "
                     f"{r['ratio_to_pyastar2d_wall']:.2f} | {r['median_cpu_s']:.3f} | "
                     f"{r['ratio_to_pyastar2d_cpu']:.2f} | {r['cost']:.3f} | "
                     f"{100 * r['cost_rel_mcp']:+.4f}% | {exp} |")
    lines += ["", "ours = exact A*, corner cutting allowed (the MCP_Geometric graph); ours-nocut = "
              "the toolkit default (no diagonal past lethal cells, a smaller graph); ours-w1.5 = "
              "weighted A* (bound 1.5). pyastar2d's path is re-costed under the common move model. "
              "MCP expansions = cells reached.", ""]
    (args.out / "astar.md").write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out / 'astar.json'} and {args.out / 'astar.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: `udav run` on 4 sample flights, the local executor against Ray with 2 workers.

Four synthetic sample flights (meadow trails of 48 frames of 960x540 at 2 fps, seeds 21-24,
an annotated frame every second frame, 6 test frames each; the UGV found by the localiser
from the first frame's box, as on a real flight) go through the whole run twice on this
machine, in the same session: ``executor: local`` (every flight in the driver, one after
another) and ``executor: ray`` on a private local Ray instance with 2 CPUs (``num_cpus: 2``),
each per-flight stage's flights as tasks. Each stage's seconds come from its marker
(``RUN/<stage>/_stage.json``); the table gives both and their ratio. The Ray run's records and
score tables are checked equal to the local run's (timings aside) before any number is
written. The segmentation is a narrow SegFormer-b0 trained 2 epochs (training is one job in
the driver in both runs; its test-frame inference fans out). The closed loop is off (it has
its own forked workers, not the executor's).

Then the registration stage alone, on the same 4 flights, on Ray with 1 CPU and with 2 CPUs
(``--only register`` on copies of the local run without its registration): its scaling
from 1 to 2 workers.

Run: ``.venv/bin/python benchmarks/executor.py``; writes ``benchmarks/results/executor.json``
and ``.md``.
"""

from __future__ import annotations

import csv
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
TIMING = {"latency_s", "latencies_s", "seconds", "elapsed_s"}
FAN_OUT = ("data", "register", "tracks", "segment", "costmap", "plan_human", "plan_astar", "plan_cudav", "score")


def config(executor: dict[str, Any]) -> dict[str, Any]:
    flights = [{"name": f"F{i}", "n_test_frames": 6,
                "synthetic": {"seed": 20 + i, "options": {"n_frames": 48, "annotate_every": 2, "lookahead_s": 12.0}}}
               for i in range(1, 5)]
    return {
        "name": "executor-bench", "flights": flights, "tracks": {"ugv": "track"},
        "split": {"block_size": 2, "val_fraction": 0.0},
        "segmentation": {"enabled": True, "source": "predicted", "config": {
            "name": "segformer-narrow", "model": {"family": "segformer", "variant": "b0",
                                                  "hidden_sizes": [16, 32, 80, 128], "decoder_hidden_size": 64},
            "train": {"epochs": 2, "batch_size": 8, "crop_size": 96, "crops_per_frame": 4, "lr": 0.004,
                      "progress": False},
            "infer": {"mode": "slide", "window": 544, "stride": 416, "batch_size": 1}}},
        "planners": {"classical_udav": {"enabled": True, "k": 5, "k_ref": 5, "taus": [0.05, 0.1, 0.2], "tau": 0.1}},
        "closed_loop": False, "m": 16, "executor": executor,
    }


def udav(cfg: dict[str, Any], out: Path, *extra: str) -> float:
    path = out.with_suffix(".yaml")
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline", "run", str(path), "--out", str(out), *extra],
                          capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        raise SystemExit(f"udav run failed ({out}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t0


def stage_seconds(run: Path) -> dict[str, float]:
    """Seconds of each stage that ran, in the run's order (``stages.json``)."""
    out = {}
    for entry in json.loads((run / "stages.json").read_text()):
        info = json.loads((run / entry["name"] / "_stage.json").read_text())
        if entry["status"] == "done":
            out[entry["name"]] = float(info["seconds"])
    return out


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING}
    return [_strip(v) for v in obj] if isinstance(obj, list) else obj


def results_of(run: Path) -> dict[str, Any]:
    """Every prediction / reference record and score row, timings removed."""
    out: dict[str, Any] = {}
    for f in sorted(run.glob("plan_*/*.jsonl")) + sorted(run.glob("*/references_*.jsonl")):
        out[str(f.relative_to(run))] = [_strip(json.loads(ln)) for ln in f.read_text().splitlines()]
    for f in sorted(run.glob("score/*/per_query.csv")):
        rows = list(csv.DictReader(f.read_text().replace(str(run), "<run>").splitlines()))
        out[str(f.relative_to(run))] = [{k: v for k, v in r.items() if k not in TIMING} for r in rows]
    return out


def main() -> int:
    RESULTS.mkdir(exist_ok=True)
    base = Path(tempfile.mkdtemp(prefix="udav-executor-bench-"))  # kept when the runs differ
    wall_local = udav(config({"kind": "local"}), base / "local")
    wall_ray = udav(config({"kind": "ray", "num_cpus": 2}), base / "ray")
    a, b = results_of(base / "local"), results_of(base / "ray")
    differ = [k for k in a if a[k] != b.get(k)] + sorted(set(b) - set(a))
    if differ:
        raise SystemExit(f"the Ray run's results differ from the local run's: {differ[:5]} (runs in {base})")
    local, ray = stage_seconds(base / "local"), stage_seconds(base / "ray")
    scaling = {}
    for cpus in (1, 2):
        run = base / f"register{cpus}"
        shutil.copytree(base / "local", run)
        shutil.rmtree(run / "register")
        udav(config({"kind": "ray", "num_cpus": cpus}), run, "--only", "register")
        scaling[cpus] = stage_seconds(run)["register"]
    n_records = sum(len(v) for k, v in a.items() if k.startswith("plan_"))
    shutil.rmtree(base)
    rows = [{"stage": s, "local_s": round(local[s], 2), "ray_s": round(ray[s], 2),
             "speedup": round(local[s] / ray[s], 2) if ray[s] > 0 else None, "fans_out": s in FAN_OUT}
            for s in local]
    out = {
        "flights": 4, "prediction_records": n_records, "records_equal": True,
        "wall_s": {"local": round(wall_local, 1), "ray": round(wall_ray, 1),
                   "speedup": round(wall_local / wall_ray, 2)},
        "stages": rows,
        "register_scaling": {"ray_1_cpu_s": round(scaling[1], 2), "ray_2_cpus_s": round(scaling[2], 2),
                             "speedup": round(scaling[1] / scaling[2], 2)},
        "machine": {"cpus": __import__("os").cpu_count(), "python": platform.python_version(),
                    "ray": __import__("ray").__version__},
    }
    (RESULTS / "executor.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = ["# `udav run`, 4 sample flights: local executor vs Ray (2 CPUs), same machine, same session", "",
             f"Records and score rows of the two runs: equal ({n_records} prediction records).", "",
             "| stage | local s | Ray s | local / Ray | per-flight tasks |", "| --- | ---: | ---: | ---: | --- |"]
    for r in rows:
        lines.append(f"| {r['stage']} | {r['local_s']:.1f} | {r['ray_s']:.1f} | {r['speedup']:.2f} | "
                     f"{'yes' if r['fans_out'] else 'no'} |")
    lines += [f"| **whole run (wall, incl. start-up)** | {wall_local:.1f} | {wall_ray:.1f} | "
              f"{wall_local / wall_ray:.2f} | |", "",
              f"Registration alone on Ray: 1 CPU {scaling[1]:.1f} s, 2 CPUs {scaling[2]:.1f} s "
              f"({scaling[1] / scaling[2]:.2f}x).", ""]
    (RESULTS / "executor.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

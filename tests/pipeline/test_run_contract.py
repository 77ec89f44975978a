"""The run contract (docs/ARCHITECTURE.md): numbers that cannot go stale.

* every stage reads only what it declares (audited file accesses of a real run);
* an incremental rerun after a config change equals a from-scratch run of the changed
  config, table by table and record by record, and ``--dry-run`` names exactly the stages
  that then run;
* kill -9 during each planning stage and during scoring, then rerun: identical to an
  uninterrupted run, with no duplicated or torn lines.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
import yaml

from pipeline.cli import main
from pipeline.commands.demo import demo_config_path
from pipeline.config import load_run_config
from pipeline.layout import RunLayout
from pipeline.run import build_stages
from tests.pipeline.conftest import REPO, AuditedRun

pytestmark = pytest.mark.slow

TIMING_KEYS = frozenset({"latency_s", "latencies_s", "seconds", "elapsed_s"})
ALL_STAGES = ["data", "split", "register", "tracks", "segment", "costmap", "plan_human", "plan_astar",
              "plan_cudav", "closed_loop", "score", "report"]


# ----------------------------------------------------------------------------- snapshots
def _strip_timings(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip_timings(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_strip_timings(v) for v in obj]
    return obj


def _csv_rows(path: Path, run: Path) -> list[list[str]]:
    """The data rows of a CSV (comment lines dropped), without timing columns; paths inside
    the run folder made relative."""
    import csv

    lines = [ln for ln in path.read_text().replace(str(run), "<run>").splitlines() if not ln.startswith("#")]
    rows = list(csv.reader(lines))
    if not rows:
        return []
    keep = [i for i, c in enumerate(rows[0]) if c not in TIMING_KEYS]
    return [[r[i] for i in keep if i < len(r)] for r in rows]


def snapshot(run: Path) -> dict[str, Any]:
    """Every table and every prediction / reference record of a run, timings removed."""
    layout = RunLayout(run)
    out: dict[str, Any] = {}
    tables = sorted(layout.report.tables.glob("*.csv")) + sorted(layout.score.dir.rglob("*.csv"))
    for f in tables:
        out[str(f.relative_to(run))] = _csv_rows(f, run)
    files = [p for name in ("plan_human", "plan_astar", "plan_cudav") for p in layout.stage(name).outputs()]  # type: ignore[attr-defined]
    files += [layout.split.references, layout.tracks.references]
    for f in files:
        text = f.read_text()
        assert text == "" or text.endswith("\n"), f"{f}: torn last line"
        recs = [_strip_timings(json.loads(ln)) for ln in text.replace(str(run), "<run>").splitlines()]
        keys = [(r["query_id"], r.get("method", r.get("kind"))) for r in recs]
        assert len(keys) == len(set(keys)), f"{f}: duplicated keys"
        out[str(f.relative_to(run))] = recs
    assert len(tables) >= 10 and len(files) >= 4, (tables, files)
    return out


def assert_same(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k] == b[k], f"{k} differs"


# ----------------------------------------------------------------------------- declared reads
def test_every_stage_reads_only_what_it_declares(audited_tiny_run: AuditedRun) -> None:
    run = audited_tiny_run.path
    layout = RunLayout(run)
    cfg = load_run_config(demo_config_path("demo-tiny"), out_dir=run)
    stages = {s.name: s for s in build_stages(cfg)}
    assert sorted(stages) == sorted(ALL_STAGES)
    seen: dict[str, set[str]] = {name: set() for name in stages}
    bad = []
    for stage, _event, path, write in audited_tiny_run.events:
        owner = layout.owner(path)
        if owner is not None and owner != stage:
            seen[stage].add(owner)
        if write:
            if owner != stage:
                bad.append(f"{stage} wrote {path}")
            continue
        if Path(path) == layout.manifest.resolve():
            continue  # the run manifest is the engine's, readable by all (stage markers are not)
        declared = {stage, *stages[stage].reads, *stages[stage].soft_reads}
        if owner is not None and owner not in declared:
            bad.append(f"{stage} read {path} of stage {owner} without declaring it")
    assert not bad, "\n".join(bad[:20])
    # the audit sees real reads (frames through scenes.images, NPZ probabilities, cost maps)
    assert {"data"} <= seen["register"] and {"segment"} <= seen["costmap"]
    assert {"costmap", "split", "data"} <= seen["plan_astar"] and {"segment"} <= seen["plan_cudav"]
    assert {"plan_astar", "plan_cudav", "tracks", "split"} <= seen["score"]
    # markers are audited too: the report reads other stages' markers (the run summary), and only
    # through its declared inputs
    marker_reads = {layout.owner(p) for st, _e, p, w in audited_tiny_run.events
                    if st == "report" and not w and Path(p).name == "_stage.json"}
    assert {"register", "segment", "plan_cudav"} <= marker_reads


def test_undeclared_config_or_stage_read_is_refused(tmp_path: Path) -> None:
    from pipeline.stages import Stage, UndeclaredRead, run_stages

    cfg = load_run_config(demo_config_path("demo-tiny"), out_dir=tmp_path / "run")
    layout = RunLayout(cfg.out_dir)

    def reads_costs(ctx: Any) -> dict[str, Any]:
        return {"k": ctx.cfg.planners.classical_udav.k, "costs": ctx.cfg.costs}

    def reads_segment(ctx: Any) -> dict[str, Any]:
        ctx.read("segment")
        return {}

    def allowed(ctx: Any) -> dict[str, Any]:
        assert not hasattr(ctx, "layout")  # no way round the declared reads
        assert set(ctx.markers()) <= {"plan_cudav"}  # markers only of declared inputs
        return {"k": ctx.cfg.planners.classical_udav.k}

    st = [Stage("plan_cudav", reads_costs, config=("planners.classical_udav",)),
          Stage("plan_vlm", reads_segment, config=()),
          Stage("plan_astar", allowed, config=("planners.classical_udav.k",), soft_reads=("plan_cudav",))]
    outs = {o.name: o for o in run_stages(layout, st, cfg, log=lambda s: None)}
    assert outs["plan_cudav"].status == "failed" and "'costs'" in outs["plan_cudav"].reason
    assert "UndeclaredRead" in outs["plan_cudav"].reason
    assert outs["plan_vlm"].status == "failed" and "'segment'" in outs["plan_vlm"].reason
    assert outs["plan_astar"].status == "done" and outs["plan_astar"].summary == {"k": 4}
    with pytest.raises(UndeclaredRead):
        from pipeline.stages import ConfigView

        _ = ConfigView(cfg, ("planners.classical_udav.k",), "x").planners.human


# ----------------------------------------------------------------------------- mutations
def _merge(base: dict[str, Any], change: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in change.items():
        out[k] = _merge(out.get(k) or {}, v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


LETHAL = "lethal"
MUTATIONS: dict[str, tuple[dict[str, Any], list[str]]] = {
    "cost_table": ({"costs": {"costs": {"background": 1.0, "water": LETHAL, "barrier": LETHAL,
                                        "vehicle": LETHAL, "person": LETHAL, "animal": LETHAL,
                                        "rock": 30.0, "bench": LETHAL, "tree": LETHAL}}},
                   ["costmap", "plan_astar", "plan_cudav", "closed_loop", "score", "report"]),
    "clearance": ({"costs": {"clearance": {"inscribed_radius": 2, "inflation_radius": 12,
                                           "cost_scaling_factor": 0.2, "inflation_cost": 50, "units": "px"}}},
                  ["costmap", "plan_astar", "plan_cudav", "closed_loop", "score", "report"]),
    "segmentation_epochs": ({"segmentation": {"config": {"train": {"epochs": 5}}}},
                            ["segment", "costmap", "plan_astar", "plan_cudav", "closed_loop", "score", "report"]),
    "classical_udav_k": ({"planners": {"classical_udav": {"k": 3}}}, ["plan_cudav", "closed_loop", "score", "report"]),
    "taus": ({"planners": {"classical_udav": {"taus": [0.02, 0.05, 0.2]}}}, ["plan_cudav", "closed_loop", "score", "report"]),
    "seeds_sampling": ({"seeds": {"sampling": 1}}, ["plan_cudav", "closed_loop", "score", "report"]),
    "m": ({"m": 12}, ["score", "report"]),
    "robot_radius_m": ({"robot_radius_m": 0.5}, ["score", "report"]),
    "split_seed": ({"seeds": {"split": 1}},
                   ["split", "tracks", "segment", "costmap", "plan_human", "plan_astar", "plan_cudav",
                    "closed_loop", "score", "report"]),
    "registration_detector": ({"registration": {"pair": {"detector": "orb"}}},
                              ["register", "tracks", "score", "report"]),
}


def _write_config(path: Path, change: dict[str, Any]) -> Path:
    base = yaml.safe_load(demo_config_path("demo-tiny").read_text())
    path.write_text(yaml.safe_dump(_merge(base, change), sort_keys=False))
    return path


def _ran(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, list[str], list[str]]:
    """(exit code, stages marked run, stages done) of one CLI call."""
    capsys.readouterr()
    rc = main(argv)
    out = capsys.readouterr().out.splitlines()
    return (rc, [ln.split()[2] for ln in out if ln.startswith("[run ]")],
            [ln.split()[1] for ln in out if ln.startswith("[done]")])


@pytest.mark.parametrize("name", list(MUTATIONS))
def test_incremental_rerun_equals_fresh_run(name: str, tiny_run: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    change, expected = MUTATIONS[name]
    cfg = _write_config(tmp_path / f"{name}.yaml", change)
    inc = tmp_path / "incremental"
    shutil.copytree(tiny_run, inc)
    rc, planned, _ = _ran(capsys, ["run", str(cfg), "--out", str(inc), "--dry-run"])
    assert rc == 0 and planned == expected, planned
    rc, _, done = _ran(capsys, ["run", str(cfg), "--out", str(inc)])
    assert rc == 0 and done == expected  # --dry-run named exactly what ran
    fresh = tmp_path / "fresh"
    rc, _, done = _ran(capsys, ["run", str(cfg), "--out", str(fresh)])
    assert rc == 0 and done == ALL_STAGES
    a, b = snapshot(inc), snapshot(fresh)
    assert_same(a, b)
    base = snapshot(tiny_run)
    changed = [k for k in a if a[k] != base.get(k)]
    assert changed, f"mutation {name} changed no table or record"  # the mutation mattered


# ----------------------------------------------------------------------------- kills
KILLER = textwrap.dedent("""
    import os, signal, sys
    target, at, torn = os.environ["KILL_TARGET"], int(os.environ["KILL_AT"]), os.environ.get("KILL_TORN") == "1"
    calls = {"n": 0}

    def kill():
        os.kill(os.getpid(), signal.SIGKILL)   # a real kill: no cleanup, no flush

    def wrap(owner, attr):
        orig = getattr(owner, attr)
        def fn(*a, **k):
            calls["n"] += 1
            if calls["n"] == at:
                if torn:
                    log, recs = a[0], list(a[1])
                    if recs:
                        text = "".join(__import__("scenes.io", fromlist=["dumps"]).dumps(r.to_json()) + "\\n"
                                       for r in recs)
                        with open(log.path, "a") as fh:
                            fh.write(text[: len(text) // 2])  # half a batch: a torn last line
                            fh.flush()
                            os.fsync(fh.fileno())
                kill()
            return orig(*a, **k)
        setattr(owner, attr, fn)

    if target == "astar":
        import baselines.astar_batch as m
        wrap(m.GridAStarPlanner, "plan")
    elif target == "append":
        import planning.log as m
        wrap(m.PredictionLog, "append")
    elif target == "score":
        import eval.outputs as m
        wrap(m, "write_score_dir")
    elif target == "closed_loop":
        import pipeline.closed_loop as m
        wrap(m, "execute_query")
    from pipeline.cli import main
    sys.exit(main(["demo", "--config", "demo-tiny", "--out", sys.argv[1]]))
""")

KILLS = {
    # stage to redo, what to kill in, the call that dies, torn line?
    "plan_astar": ("plan_astar", "astar", 7, False),       # during the second frame's queries
    "plan_astar_torn": ("plan_astar", "append", 2, True),  # first A* frame ok, the second torn mid-write
    "plan_cudav_torn": ("plan_cudav", "append", 2, True),  # second batch of 8 queries torn
    "score": ("score", "score", 2, False),                 # pathguide scores written, executed not
    "closed_loop": ("closed_loop", "closed_loop", 4, False),  # three queries driven, the fourth not
}


@pytest.mark.parametrize("name", list(KILLS))
def test_killed_run_resumes_to_identical_results(name: str, tiny_run: Path, tmp_path: Path) -> None:
    stage, target, at, torn = KILLS[name]
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    for st in ALL_STAGES[ALL_STAGES.index(stage):]:
        shutil.rmtree(run / st)
    env = {**os.environ, "KILL_TARGET": target, "KILL_AT": str(at), "KILL_TORN": "1" if torn else "0"}
    proc = subprocess.run([sys.executable, "-c", KILLER, str(run)], env=env, capture_output=True,
                          text=True, timeout=600, cwd=REPO)
    assert proc.returncode == -9, proc.stdout[-2000:] + proc.stderr[-2000:]
    marker = json.loads((run / stage / "_stage.json").read_text())
    assert marker["status"] == "running"
    if stage.startswith("plan") or stage == "closed_loop":
        files = sorted((run / stage).glob("*.jsonl"))
        assert files
        text = "".join(p.read_text() for p in files)
        if torn:
            assert any(not p.read_text().endswith("\n") for p in files if p.stat().st_size)
        assert 0 < text.count("\n")  # the batches before the kill were kept
    assert main(["demo", "--config", "demo-tiny", "--out", str(run)]) == 0
    assert json.loads((run / stage / "_stage.json").read_text())["status"] == "done"
    assert_same(snapshot(run), snapshot(tiny_run))


def test_editing_a_real_flight_changes_the_keys(tiny_run: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """A real flight is an input outside the run folder: its files' signature enters the data
    stage's key, so an edited label (or frame) redoes everything downstream."""
    flight = tmp_path / "S1"
    shutil.copytree(tiny_run / "data" / "flights" / "S1", flight)
    base = yaml.safe_load(demo_config_path("demo-tiny").read_text())
    base["flights"] = [{"name": "S1", "path": str(flight), "n_test_frames": 2}]
    cfg = tmp_path / "real.yaml"
    cfg.write_text(yaml.safe_dump(base))
    out = tmp_path / "run"
    assert _ran(capsys, ["run", str(cfg), "--out", str(out), "--only", "data"])[2] == ["data"]
    rc, planned, _ = _ran(capsys, ["run", str(cfg), "--out", str(out), "--dry-run"])
    assert rc == 0 and "data" not in planned and planned[0] == "split"
    label = sorted((flight / "labels").glob("*.json"))[0]
    label.write_text(label.read_text().replace('"shapes"', '"shapes" ', 1))
    rc, planned, _ = _ran(capsys, ["run", str(cfg), "--out", str(out), "--dry-run"])
    assert planned == ALL_STAGES

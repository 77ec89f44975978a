"""``executor: ray``: the tiny demo on a local Ray cluster (``ray.init(num_cpus=2)``) gives the
local run's tables and records, with a worker killed mid-stage (Ray retries it); a driver killed mid-stage
resumes without redoing finished records; the VLM rows are planned on a pool of actors with the
driver keeping the response cache; a cluster that does not answer is one line.

Every Ray run is a child process (its private cluster ends with it)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from pipeline.commands.demo import demo_config_path
from pipeline.executor import SCRATCH_PREFIX
from tests.pipeline.conftest import REPO
from tests.pipeline.test_run_contract import ALL_STAGES, _strip_timings, assert_same, snapshot

ray = pytest.importorskip("ray")  # the [ray] extra; CI installs it (make install-dev)
pytestmark = pytest.mark.slow


def _config(path: Path, **change: Any) -> Path:
    cfg = yaml.safe_load(demo_config_path("demo-tiny").read_text())
    cfg["executor"] = {"kind": "ray", "num_cpus": 2}
    cfg.update(change)
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def _udav(*argv: str, env: dict[str, str] | None = None, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline", *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env={**os.environ, **(env or {})})


def _no_scratch_paths(run: Path) -> None:
    """No output names a task's scratch folder (the driver wrote everything in its place)."""
    for p in run.rglob("*"):
        if p.is_file() and p.suffix in (".json", ".jsonl", ".csv", ".md"):
            assert SCRATCH_PREFIX not in p.read_text(errors="replace"), p


def _fresh_from(tiny_run: Path, run: Path, stage: str) -> None:
    """``run``: the tiny demo's folder with ``stage`` and everything after it removed."""
    shutil.copytree(tiny_run, run)
    for st in ALL_STAGES[ALL_STAGES.index(stage):]:
        shutil.rmtree(run / st)


# ----------------------------------------------------------------------------- kills
def _descendants(pid: int) -> set[int]:
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parents[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - out
        out |= frontier
    return out


def _title(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
    except OSError:
        return ""


def test_ray_run_equals_the_local_run_even_when_a_worker_dies(tiny_run: Path, tmp_path: Path) -> None:
    """The whole tiny demo on ``ray.init(num_cpus=2)``, with the worker of one classical UDAV
    batch SIGKILLed mid-task: Ray reruns the batch, and every table and record equals the
    local run's."""
    run = tmp_path / "ray"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "run", str(_config(tmp_path / "ray.yaml")),
                             "--out", str(run)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO)
    killed: list[str] = []

    def watch() -> None:  # SIGKILL the first worker seen running a classical UDAV batch
        while proc.poll() is None and not killed:
            for pid in _descendants(proc.pid):
                title = _title(pid)
                if title.startswith("ray::plan_cudav:"):
                    time.sleep(0.2)  # mid-task
                    os.kill(pid, signal.SIGKILL)
                    killed.append(title)
                    return
            time.sleep(0.02)

    watcher = threading.Thread(target=watch)
    watcher.start()
    out, err = proc.communicate(timeout=1500)  # a hang guard, not a timing: a loaded machine takes 10 min
    watcher.join()
    assert killed, "no plan_cudav task was seen"
    assert proc.returncode == 0, out[-3000:] + err[-3000:]
    done = [ln.split()[1] for ln in out.splitlines() if ln.startswith("[done]")]
    assert done == ALL_STAGES
    # every per-flight stage went through Ray tasks (one progress bar each, over all flights)
    for stage in ("data", "register", "tracks", "segment", "costmap", "plan_astar", "plan_cudav", "score"):
        assert f"{stage}: 100%" in err, stage
    assert json.loads((run / "manifest.json").read_text())["config"]["executor"]["kind"] == "ray"
    assert_same(snapshot(run), snapshot(tiny_run))
    _no_scratch_paths(run)
    # the executor is not in any stage key: the local config finds the Ray run up to date
    local = _udav("demo", "--config", "demo-tiny", "--out", str(run), "--dry-run")
    assert local.returncode == 0 and "[run " not in local.stdout, local.stdout


KILL_DRIVER = textwrap.dedent("""
    import os, signal, sys
    import planning.log as m
    orig, calls = m.PredictionLog.append, {"n": 0}
    def append(self, recs):
        n = orig(self, recs)
        if "cudav" in self.path.name:
            calls["n"] += 1
            if calls["n"] == 1:  # the first batch is on disk, then the driver dies
                os.kill(os.getpid(), signal.SIGKILL)
        return n
    m.PredictionLog.append = append
    from pipeline.cli import main
    sys.exit(main(["run", sys.argv[1], "--out", sys.argv[2]]))
""")


def test_a_killed_driver_resumes_without_redoing_finished_records(tiny_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    _fresh_from(tiny_run, run, "plan_cudav")
    cfg = _config(tmp_path / "ray.yaml")
    proc = subprocess.Popen([sys.executable, "-c", KILL_DRIVER, str(cfg), str(run)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    seen: set[int] = set()
    while proc.poll() is None:
        seen |= _descendants(proc.pid)
        time.sleep(0.1)
    proc.communicate()
    for pid in seen:  # the private cluster's agents outlive a SIGKILLed driver
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    assert proc.returncode == -9
    assert json.loads((run / "plan_cudav" / "_stage.json").read_text())["status"] == "running"
    before = {(r["query_id"], r["method"]): r for f in (run / "plan_cudav").glob("*.jsonl")
              for r in map(json.loads, f.read_text().splitlines())}
    assert before
    again = _udav("run", str(cfg), "--out", str(run))
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    after = {(r["query_id"], r["method"]): r for f in (run / "plan_cudav").glob("*.jsonl")
             for r in map(json.loads, f.read_text().splitlines())}
    assert all(after[k] == v for k, v in before.items())  # kept as written, latencies included
    summary = json.loads((run / "plan_cudav" / "_stage.json").read_text())["summary"]
    planned = sum(v["planned"] for k, v in summary.items() if isinstance(v, dict) and "planned" in v)
    assert planned == len(after) - len(before) > 0  # only what the kill lost was planned again
    assert_same(snapshot(run), snapshot(tiny_run))


# ----------------------------------------------------------------------------- the VLM pool
def _vlm_records(run: Path) -> list[dict[str, Any]]:
    return [_strip_timings(json.loads(ln)) for f in sorted((run / "plan_vlm").glob("*.jsonl"))
            if not f.name.endswith(".cache.jsonl") for ln in f.read_text().splitlines()]


def _uncached(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _uncached(v) for k, v in obj.items() if k != "cached"}
    return [_uncached(v) for v in obj] if isinstance(obj, list) else obj


def _cache_keys(run: Path) -> set[str]:
    return {json.loads(ln)["key"] for f in (run / "plan_vlm").glob("*.cache.jsonl")
            for ln in f.read_text().splitlines()}


def test_vlm_queries_are_planned_on_an_actor_pool_with_the_drivers_cache(tiny_run: Path, tmp_path: Path) -> None:
    from pipeline.cli import main
    from tests.vlm._server import ScriptedServer

    with ScriptedServer(lifetime_s=600) as a, ScriptedServer(lifetime_s=600) as b:
        vlm = {"backend": "openai", "modes": ["deterministic", "udav"],
               "config": {"openai": {"model": "qwen-test", "base_urls": [a.url, b.url], "backoff_s": 0.01},
                          "sampler": {"max_pixels": 200_000}, "udav": {"k": 3, "k_ref": 2, "taus": [0.1, 0.3]}}}
        planners = {**yaml.safe_load(demo_config_path("demo-tiny").read_text())["planners"], "vlm": vlm}
        cfg = _config(tmp_path / "vlm.yaml", planners=planners, closed_loop=False)
        local, remote = tmp_path / "local", tmp_path / "ray"
        shutil.copytree(tiny_run, local)
        shutil.copytree(tiny_run, remote)
        assert main(["run", str(cfg), "--out", str(local), "--executor", "local"]) == 0
        n_local = len(a.requests) + len(b.requests)
        proc = _udav("run", str(cfg), "--out", str(remote))
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        assert "plan_vlm: 100%" in proc.stderr
        n_ray = len(a.requests) + len(b.requests) - n_local
        assert a.violations == [] and b.violations == []
        recs = _vlm_records(remote)
        assert recs and recs == _vlm_records(local)
        assert {r["method"] for r in recs} >= {"qwen_det", "qwen_medoid_k3", "qwen_udav_tau0.10"}
        assert n_ray == n_local > 0
        # the driver wrote the answers the actors got into the run's cache, and the manifest
        assert _cache_keys(remote) == _cache_keys(local) and len(_cache_keys(remote)) == n_ray
        manifests = [json.loads((r / "plan_vlm" / "vlm_udav.jsonl.manifest.json").read_text())
                     for r in (local, remote)]
        assert manifests[1]["model_ids"] == manifests[0]["model_ids"]
        assert manifests[1]["model_ids"]["vlm"] == "openai:qwen-test"
        assert manifests[1]["sampler_settings_hash"] == manifests[0]["sampler_settings_hash"]
        # planned again from the cache alone: no request reaches either server
        for f in (remote / "plan_vlm").glob("vlm_*.jsonl"):
            if not f.name.endswith(".cache.jsonl"):
                f.unlink()
        n_before = len(a.requests) + len(b.requests)
        again = _udav("run", str(cfg), "--out", str(remote), "--from", "plan_vlm")
        assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
        assert len(a.requests) + len(b.requests) == n_before
        assert _uncached(_vlm_records(remote)) == _uncached(recs)  # the same answers, now marked cached
    assert_same(snapshot(remote), snapshot(local))


# ----------------------------------------------------------------------------- errors
def test_an_unreachable_cluster_is_one_line(tmp_path: Path) -> None:
    """A closed port, and a port that answers but is no Ray head (Ray's own retry lines are
    not shown)."""
    import socket

    cfg = _config(tmp_path / "ray.yaml")
    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen(8)
        not_ray = f"127.0.0.1:{other.getsockname()[1]}"
        for address, why in (("127.0.0.1:9", "(connection refused)"), (not_ray, "(no answer within 1 s)")):
            proc = _udav("run", str(cfg), "--out", str(tmp_path / "run"), "--address", address,
                         env={"UDAV_RAY_CONNECT_TIMEOUT": "1"}, timeout=120)
            assert proc.returncode == 1
            lines = proc.stderr.strip().splitlines()
            assert len(lines) == 1, proc.stderr
            assert lines[0].startswith("udav run: error: key 'executor.address': no Ray cluster answers at "
                                       f"{address} "), lines[0]
            assert why in lines[0] and "ray start --head" in lines[0]
            assert not (tmp_path / "run" / "data").exists()  # nothing ran


TASK_ERRORS = textwrap.dedent("""
    from scenes.errors import DataFormatError
    from pipeline.executor import ExecutorConfig, RayExecutor, TaskError
    ex = RayExecutor(ExecutorConfig(kind="ray", num_cpus=2))

    def bad_flight(item):
        if item == "D2":
            raise DataFormatError("frame 7 is truncated.", path="/data/D2/frames/7.png", fix="re-export it")
        return item

    def bug(item):
        return 1 // 0

    for fn, want in ((bad_flight, DataFormatError), (bug, TaskError)):
        try:
            list(ex.map(fn, ["D1", "D2"], labels=["flight D1", "flight D2"], desc="register"))
        except want as err:
            print(type(err).__name__, "|", err)
""")


def test_a_task_error_comes_back_as_the_toolkits_line_with_its_flight() -> None:
    proc = subprocess.run([sys.executable, "-c", TASK_ERRORS], capture_output=True, text=True, timeout=300,
                          cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert lines[0] == ("DataFormatError | flight D2: /data/D2/frames/7.png: frame 7 is truncated. "
                        "Fix: re-export it")
    assert lines[1].startswith("TaskError | flight D") and "ZeroDivisionError: integer division" in lines[1]
    assert "Traceback" not in proc.stdout

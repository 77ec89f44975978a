"""A small stage engine: hash-keyed outputs, skip-if-done, dry-run explanations.

Each stage writes into ``RUN/<stage>/`` and finishes by writing ``RUN/<stage>/_stage.json``
with the key (hash of the stage's config section and the keys of the stages it reads).
A rerun skips a stage whose stored key equals the new key; a changed config changes the
key of that stage and of every stage downstream of it. Work inside a stage (e.g. one
planned query) is made resumable by the stage itself through append-only JSONL files.

Written by hand because the dependency graph is a fixed, short chain: a workflow engine
(snakemake, luigi) would add a process model and its own CLI for nothing we need.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scenes.io import read_json, stable_hash, write_json


@dataclass(frozen=True)
class Stage:
    """One step of the run.

    Attributes:
        name: folder name under the run directory and the value of ``--only/--from``.
        inputs: names of the stages whose outputs it reads (their keys enter its key).
        params: the config section that shapes its outputs (hashed).
        fn: does the work; receives the stage folder; returns a small JSON summary.
    """

    name: str
    inputs: tuple[str, ...]
    params: Any
    fn: Callable[[Path], dict[str, Any]]
    description: str = ""
    soft_inputs: tuple[str, ...] = ()
    """Stages whose outputs are used when they exist: their keys enter this stage's key,
    but their failure does not stop this stage (e.g. scoring without the VLM rows)."""


@dataclass
class StageOutcome:
    name: str
    status: str  # done | skipped | failed | not-run
    reason: str
    seconds: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)


def stage_keys(stages: list[Stage], run_dir: Path | None = None) -> dict[str, str]:
    """Key of each stage: its params, its hard inputs' keys and, for soft inputs, the key
    they finished with on disk ("absent" when they have not finished)."""
    keys: dict[str, str] = {}
    for st in stages:
        soft = [(stored_key(run_dir, i) if run_dir is not None else None) or "absent"
                for i in st.soft_inputs]
        keys[st.name] = stable_hash(st.name, st.params, [keys[i] for i in st.inputs if i in keys], soft)
    return keys


def stored_key(run_dir: Path, name: str) -> str | None:
    marker = run_dir / name / "_stage.json"
    if not marker.is_file():
        return None
    try:
        data = read_json(marker)
    except Exception:  # a corrupt marker only means "redo"
        return None
    return data.get("key") if data.get("status") == "done" else None


def plan_stages(run_dir: Path, stages: list[Stage], *, only: str | None = None,
                from_stage: str | None = None) -> list[tuple[Stage, bool, str, str]]:
    """Decide for each stage whether it runs and why. Returns (stage, run?, reason, key)."""
    names = [s.name for s in stages]
    for flag, value in (("--only", only), ("--from", from_stage)):
        if value is not None and value not in names:
            from scenes.errors import ConfigError

            raise ConfigError(f"{flag} {value!r} is not a stage.", fix=f"choose one of {', '.join(names)}")
    keys = stage_keys(stages, run_dir)
    decisions = []
    forced_from = names.index(from_stage) if from_stage else None
    for i, st in enumerate(stages):
        key = keys[st.name]
        old = stored_key(run_dir, st.name)
        if only is not None and st.name != only:
            run, why = False, "not selected (--only)"
        elif forced_from is not None and i >= forced_from:
            run, why = True, f"--from {from_stage}"
        elif only is not None and old != key:
            run, why = True, "selected (--only); outputs missing or stale"
        elif old is None:
            run, why = True, "no finished outputs yet"
        elif old != key:
            run, why = True, "config or inputs changed"
        elif forced_from is not None and i < forced_from:
            run, why = False, "before --from; up to date"
        else:
            run, why = False, "up to date"
        decisions.append((st, run, why, key))
    return decisions


def run_stages(run_dir: Path, stages: list[Stage], *, only: str | None = None,
               from_stage: str | None = None, dry_run: bool = False,
               log: Callable[[str], None] = print) -> list[StageOutcome]:
    """Run the stages that need running; a failed stage is recorded and downstream stages
    that read it are marked not-run, while independent stages still run."""
    outcomes: list[StageOutcome] = []
    failed: set[str] = set()
    for idx in range(len(stages)):
        # decide each stage when it is reached: soft inputs may just have finished
        st, should_run, reason, key = plan_stages(run_dir, stages, only=only, from_stage=from_stage)[idx]
        if dry_run:
            log(f"[{'run ' if should_run else 'skip'}] {st.name:<12} {reason}")
            outcomes.append(StageOutcome(st.name, "planned" if should_run else "skipped", reason))
            continue
        blocked = [i for i in st.inputs if i in failed]
        if blocked:
            failed.add(st.name)
            outcomes.append(StageOutcome(st.name, "not-run", f"input stage {blocked[0]} failed"))
            log(f"[----] {st.name:<12} not run: input stage {blocked[0]} failed")
            continue
        if not should_run:
            marker = run_dir / st.name / "_stage.json"
            summary = read_json(marker).get("summary", {}) if marker.is_file() else {}
            outcomes.append(StageOutcome(st.name, "skipped", reason, summary=summary))
            log(f"[skip] {st.name:<12} {reason}")
            continue
        out_dir = run_dir / st.name
        out_dir.mkdir(parents=True, exist_ok=True)
        log(f"[run ] {st.name:<12} {reason}" + (f" -- {st.description}" if st.description else ""))
        t0 = time.perf_counter()
        try:
            summary = st.fn(out_dir) or {}
        except Exception as err:  # noqa: BLE001 -- recorded as the stage's result, see below
            from scenes.errors import ToolkitError

            seconds = time.perf_counter() - t0
            failed.add(st.name)
            why = f"{type(err).__name__}: {err}"
            write_json(out_dir / "_stage.json", {"status": "failed", "key": key,
                                                 "reason": why, "seconds": seconds})
            outcomes.append(StageOutcome(st.name, "failed", why, seconds))
            log(f"[FAIL] {st.name:<12} {why}")
            if not isinstance(err, ToolkitError):
                import traceback

                traceback.print_exc()
            continue
        seconds = time.perf_counter() - t0
        write_json(out_dir / "_stage.json", {"status": "done", "key": key,
                                             "seconds": seconds, "summary": summary})
        outcomes.append(StageOutcome(st.name, "done", reason, seconds, summary))
        log(f"[done] {st.name:<12} {seconds:.1f} s")
    return outcomes

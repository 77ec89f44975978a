"""The stage engine: chained stage keys, declared reads, skip-if-done, dry-run explanations.

Each stage declares, once, what it reads (:class:`Stage`):

* ``config``: dotted keys of the run config (``"costs"``, ``"planners.classical_udav"``);
  the stage function sees the config only through a :class:`ConfigView` that raises
  :class:`UndeclaredRead` for any other key, so a key it uses is a key it hashes;
* ``reads`` / ``soft_reads``: the upstream stages whose outputs it reads, reached only
  through :meth:`StageContext.read`, which raises for an undeclared stage;
* ``external``: a digest of inputs outside the run folder (a real flight's files).

Its key is the hash of those config values, the external digest and the keys of the
stages it reads, so a change anywhere upstream changes the key of every stage below.
A rerun skips a stage whose finished key equals its new key ("up to date"). A stage
whose key changed starts from an empty folder (``fresh_on_change``), except the
planning stages, whose prediction records carry their own provenance and are kept or
redone one by one (:class:`planning.log.PredictionLog`). A killed stage leaves a
``running`` marker with its key: rerun with the same key it resumes its own work.

Soft reads are outputs used when they exist (scoring without the VLM rows when the VLM
stage failed): their key enters when they finished, "absent" otherwise. ``--dry-run``
assumes every stage succeeds, so it lists exactly the stages a successful run then runs.

Written by hand because the graph is a short fixed chain: a workflow engine (snakemake,
luigi) brings its own process model and CLI and none of the declared-read checks.
"""

from __future__ import annotations

import contextvars
import dataclasses
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.layout import MARKER, RunLayout, StageOutputs, StageStatus, planning_stages
from scenes.errors import ConfigError, ToolkitError
from scenes.io import stable_hash, to_jsonable, write_json

#: The stage running now (for tests that audit which files a stage touches).
CURRENT_STAGE: contextvars.ContextVar[str | None] = contextvars.ContextVar("udav_stage", default=None)


class UndeclaredRead(RuntimeError):
    """A stage read a config key or a stage's outputs it did not declare (a bug in the stage)."""


# ----------------------------------------------------------------------------- config view
WHOLE = "*"
"""Declared by a stage that reads the whole config (it writes the run's manifest into its outputs)."""
UNHASHED = ("out_dir", "executor")
"""Top-level keys that never change what a stage writes (where the run folder is, where its
work runs: a run on a Ray cluster equals the local run, :mod:`pipeline.executor`)."""


def _covered(path: str, declared: Iterable[str]) -> bool:
    return any(d == WHOLE or path == d or path.startswith(d + ".") for d in declared)


def config_value(cfg: Any, key: str) -> Any:
    """The value at dotted ``key`` of a (dataclass) config."""
    obj = cfg
    for part in key.split("."):
        obj = obj[part] if isinstance(obj, dict) else getattr(obj, part)
    return obj


class ConfigView:
    """Read-only view of a config that allows only the declared dotted keys (and their parents
    as further views). A declared key returns the real value, sub-tree and all."""

    def __init__(self, obj: Any, declared: tuple[str, ...], stage: str, prefix: str = "") -> None:
        object.__setattr__(self, "_obj", obj)
        object.__setattr__(self, "_declared", declared)
        object.__setattr__(self, "_stage", stage)
        object.__setattr__(self, "_prefix", prefix)

    def __getattr__(self, name: str) -> Any:
        path = f"{self._prefix}{name}"
        value = getattr(self._obj, name)
        if _covered(path, self._declared):
            return value
        if any(d.startswith(path + ".") for d in self._declared):
            return ConfigView(value, self._declared, self._stage, path + ".")
        raise UndeclaredRead(f"stage {self._stage!r} read config key {path!r}, which it does not "
                             f"declare (declared: {', '.join(self._declared) or 'none'})")

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("the run config is read-only inside a stage")


# ----------------------------------------------------------------------------- stages
@dataclass(frozen=True)
class Stage:
    """One step of the run.

    Attributes:
        name: folder name under the run directory and the value of ``--only/--from``.
        fn: does the work; receives a :class:`StageContext`; returns a small JSON summary.
        config: dotted run-config keys it reads (hashed into its key).
        reads: stages whose outputs it needs (their keys enter its key; their failure stops it).
        soft_reads: stages whose outputs it uses when they finished (key or "absent").
        external: digest of inputs outside the run folder, computed when keys are.
        fresh_on_change: start from an empty folder when the key changed.
        version: bump when the stage's code changes what it writes.
        settings: the config section a planning stage plans with (``ctx.settings``), a dotted
            key among ``config``.
    """

    name: str
    fn: Callable[[StageContext], dict[str, Any]]
    config: tuple[str, ...] = ()
    reads: tuple[str, ...] = ()
    soft_reads: tuple[str, ...] = ()
    external: Callable[[], Any] | None = None
    fresh_on_change: bool = True
    version: int = 1
    description: str = ""
    settings: str | None = None

    def params(self, cfg: Any) -> dict[str, Any]:
        """The declared config values (what enters the key)."""
        out = {}
        for k in self.config:
            if k == WHOLE:
                out[k] = {n: v for n, v in to_jsonable(cfg).items() if n not in UNHASHED}
            else:
                out[k] = to_jsonable(config_value(cfg, k))
        return out


class StageContext:
    """What a running stage may touch: its declared config, its own folder, declared inputs.

    There is no way round the declared reads: the run layout is private, other stages'
    outputs and markers come only through :meth:`read`, :meth:`soft` and :meth:`markers`.
    """

    def __init__(self, stage: Stage, cfg: Any, layout: RunLayout, executor: Any = None) -> None:
        from pipeline.executor import LocalExecutor

        self.stage = stage
        self.cfg = ConfigView(cfg, stage.config, stage.name)
        self._layout = layout
        self.out: Any = layout.stage(stage.name)
        self.executor: Any = executor if executor is not None else LocalExecutor()
        """Where the stage's per-flight work runs (:mod:`pipeline.executor`); results come back here."""

    @property
    def dir(self) -> Path:
        return Path(self.out.dir)

    @property
    def settings(self) -> Any:
        """The config section of a planning stage (its spec's ``planners.<section>``)."""
        if self.stage.settings is None:
            raise UndeclaredRead(f"stage {self.stage.name!r} has no planner settings")
        return config_value(self.cfg, self.stage.settings)

    def _declared(self, name: str) -> bool:
        return name in self.stage.reads or name in self.stage.soft_reads

    def read(self, name: str) -> Any:
        """The outputs of stage ``name`` (declared in ``reads`` or ``soft_reads``)."""
        if not self._declared(name):
            raise UndeclaredRead(f"stage {self.stage.name!r} read the outputs of {name!r}, which it "
                                 "does not declare")
        return self._layout.stage(name)

    def soft(self, name: str) -> Any | None:
        """The outputs of soft input ``name`` when it finished, else None."""
        if name not in self.stage.soft_reads:
            raise UndeclaredRead(f"stage {self.stage.name!r}: {name!r} is not a soft input")
        out = self._layout.stage(name)
        return out if out.done else None

    def markers(self) -> dict[str, dict[str, Any]]:
        """name -> marker (status, key, reason, seconds, summary) of every declared input stage
        that has one, in the run's order."""
        names = [n for n in self._layout.stage_names() if self._declared(n)]
        return {n: info for n in names if (info := self._layout.stage(n).info()) is not None}

    def prediction_files(self) -> list[Path]:
        """The prediction files of the planning stages this stage reads (soft ones when finished)."""
        files: list[Path] = []
        for name in planning_stages():
            out = self.read(name) if name in self.stage.reads else (
                self.soft(name) if name in self.stage.soft_reads else None)
            if out is not None:
                files += out.outputs()
        return files

    @property
    def run_manifest(self) -> dict[str, Any]:
        from scenes.io import read_json

        data: dict[str, Any] = read_json(self._layout.manifest, "run manifest")
        return data


@dataclass
class StageOutcome:
    name: str
    status: StageStatus
    reason: str
    seconds: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)
    key: str = ""


def _key(st: Stage, cfg: Any, upstream: dict[str, str], soft: dict[str, str]) -> str:
    ext = st.external() if st.external is not None else None
    return stable_hash(st.name, st.version, st.params(cfg), ext,
                       sorted((i, upstream[i]) for i in st.reads), sorted(soft.items()))


def _check_graph(stages: list[Stage]) -> None:
    seen: set[str] = set()
    for st in stages:
        missing = [i for i in st.reads if i not in seen]
        if missing:
            raise ValueError(f"stage {st.name} reads {missing}, which do not come before it")
        seen.add(st.name)


def expected_keys(stages: list[Stage], cfg: Any) -> dict[str, str]:
    """The key of every stage when every stage succeeds (what ``--dry-run`` compares with)."""
    _check_graph(stages)
    keys: dict[str, str] = {}
    names = {s.name for s in stages}
    for st in stages:
        soft = {i: keys[i] if i in keys else ("absent" if i in names else "disabled") for i in st.soft_reads}
        keys[st.name] = _key(st, cfg, keys, soft)
    return keys


def stored(layout: RunLayout, name: str) -> tuple[str | None, str | None]:
    """(status, key) of a stage's marker; (None, None) when it never started."""
    info = layout.stage(name).info()
    if info is None:
        return None, None
    return info.get("status"), info.get("key")


def _decide(i: int, st: Stage, key: str, layout: RunLayout, names: list[str], only: str | None,
            from_idx: int | None) -> tuple[bool, str]:
    status, old = stored(layout, st.name)
    done = old if status == StageStatus.DONE else None
    if only is not None and st.name != only:
        return False, "not selected (--only)"
    if from_idx is not None and i >= from_idx:
        return True, f"--from {names[from_idx]}"
    if done == key:
        return False, "up to date"
    if status == StageStatus.RUNNING and old == key:
        return True, "interrupted; resuming"
    if old is None:
        return True, "no finished outputs yet"
    if status == StageStatus.RUNNING:
        return True, "an interrupted run had another config; starting again"
    if status == StageStatus.FAILED:
        return True, "last run failed"
    return True, "config or inputs changed"


def plan_stages(layout: RunLayout, stages: list[Stage], cfg: Any, *, only: str | None = None,
                from_stage: str | None = None) -> list[tuple[Stage, bool, str, str]]:
    """Decide for each stage whether it runs and why, assuming the stages before succeed.
    Returns (stage, run?, reason, expected key)."""
    names = [s.name for s in stages]
    for flag, value in (("--only", only), ("--from", from_stage)):
        if value is not None and value not in names:
            raise ConfigError(f"{flag} {value!r} is not a stage.", fix=f"choose one of {', '.join(names)}")
    keys = expected_keys(stages, cfg)
    from_idx = names.index(from_stage) if from_stage else None
    return [(st, *_decide(i, st, keys[st.name], layout, names, only, from_idx), keys[st.name])
            for i, st in enumerate(stages)]


def _clear(folder: Path) -> None:
    """Empty a stage folder (it is about to be rebuilt under a new key)."""
    for p in folder.iterdir():
        if p.name.startswith(".") and p.name.endswith(".lock"):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def run_stages(layout: RunLayout, stages: list[Stage], cfg: Any, *, only: str | None = None,
               from_stage: str | None = None, dry_run: bool = False,
               log: Callable[[str], None] = print, executor: Any = None) -> list[StageOutcome]:
    """Run the stages that need running; a failed stage is recorded and the stages that read
    it are not run, while independent stages still run. ``executor`` runs their per-flight
    work (default: in this process)."""
    if dry_run:
        return [StageOutcome(st.name, StageStatus.PLANNED if run else StageStatus.SKIPPED, why, key=key)
                for st, run, why, key in _log_plan(plan_stages(layout, stages, cfg, only=only,
                                                               from_stage=from_stage), log)]
    names = [s.name for s in stages]
    plan_stages(layout, stages, cfg, only=only, from_stage=from_stage)  # validates --only/--from
    from_idx = names.index(from_stage) if from_stage else None
    outcomes: list[StageOutcome] = []
    failed: set[str] = set()
    keys: dict[str, str] = {}
    for i, st in enumerate(stages):
        soft: dict[str, str] = {}
        for s in st.soft_reads:
            status, k = stored(layout, s)
            done = status == StageStatus.DONE and s not in failed and k is not None
            soft[s] = "disabled" if s not in names else (k if done and k else "absent")
        blocked = [r for r in st.reads if r in failed]
        if blocked:
            failed.add(st.name)
            outcomes.append(StageOutcome(st.name, StageStatus.NOT_RUN, f"input stage {blocked[0]} failed"))
            log(f"[----] {st.name:<12} not run: input stage {blocked[0]} failed")
            continue
        upstream = {r: keys[r] for r in st.reads}
        key = _key(st, cfg, upstream, soft)
        keys[st.name] = key
        should_run, reason = _decide(i, st, key, layout, names, only, from_idx)
        out = layout.stage(st.name)
        if not should_run:
            outcomes.append(StageOutcome(st.name, StageStatus.SKIPPED, reason, summary=out.summary(), key=key))
            log(f"[skip] {st.name:<12} {reason}")
            continue
        outcomes.append(_run_one(st, cfg, layout, key, reason, out, failed, log, executor))
    return outcomes


def _log_plan(plan: list[tuple[Stage, bool, str, str]], log: Callable[[str], None]
              ) -> list[tuple[Stage, bool, str, str]]:
    for st, run, why, _ in plan:
        log(f"[{'run ' if run else 'skip'}] {st.name:<12} {why}")
    return plan


def _run_one(st: Stage, cfg: Any, layout: RunLayout, key: str, reason: str, out: StageOutputs,
             failed: set[str], log: Callable[[str], None], executor: Any = None) -> StageOutcome:
    status, old = stored(layout, st.name)
    out.dir.mkdir(parents=True, exist_ok=True)
    if st.fresh_on_change and not (status == StageStatus.RUNNING and old == key):
        _clear(out.dir)
    write_json(out.marker, {"status": StageStatus.RUNNING, "key": key, "params": st.params(cfg)})
    log(f"[run ] {st.name:<12} {reason}" + (f" -- {st.description}" if st.description else ""))
    t0 = time.perf_counter()
    token = CURRENT_STAGE.set(st.name)
    try:
        summary = st.fn(StageContext(st, cfg, layout, executor)) or {}
    except Exception as err:  # noqa: BLE001 -- recorded as the stage's result, see below
        seconds = time.perf_counter() - t0
        failed.add(st.name)
        why = f"{type(err).__name__}: {err}"
        write_json(out.marker, {"status": StageStatus.FAILED, "key": key, "reason": why, "seconds": seconds})
        log(f"[FAIL] {st.name:<12} {why}")
        if not isinstance(err, ToolkitError):
            import traceback

            traceback.print_exc()
        return StageOutcome(st.name, StageStatus.FAILED, why, seconds, key=key)
    finally:
        CURRENT_STAGE.reset(token)
    seconds = time.perf_counter() - t0
    write_json(out.marker, {"status": StageStatus.DONE, "key": key, "seconds": seconds, "summary": summary,
                            "params": st.params(cfg)})
    for line in summary.get("warnings", ()):  # results that hold but deserve a look (a frame check)
        log(f"[warn] {st.name:<12} {line}")
    log(f"[done] {st.name:<12} {seconds:.1f} s")
    return StageOutcome(st.name, StageStatus.DONE, reason, seconds, summary, key)


def outcomes_json(outcomes: list[StageOutcome]) -> list[dict[str, Any]]:
    return [dataclasses.asdict(o) for o in outcomes]


__all__ = ["MARKER", "ConfigView", "Stage", "StageContext", "StageOutcome", "StageStatus", "UndeclaredRead",
           "config_value", "expected_keys", "plan_stages", "run_stages"]

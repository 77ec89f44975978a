"""The stage engine: skip when up to date, redo what a config change touches, failures recorded."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.config import run_config_from_mapping
from pipeline.layout import RunLayout, StageOutputs
from pipeline.stages import Stage, run_stages
from scenes.errors import ConfigError


@dataclass(frozen=True)
class Cfg:
    a: int = 1
    b: int = 0
    flag: bool = False


def _layout(tmp_path: Path) -> RunLayout:
    """A layout whose stage folders are named a, b, c, d (the toy chain below)."""
    lay = RunLayout(tmp_path)
    for name in "abcd":
        setattr(lay, name, StageOutputs(tmp_path, name))
    return lay


def _stages(calls: list[str], fail_b: bool = False, soft_d: bool = False) -> list[Stage]:
    def mk(name: str, fail: bool = False):
        def fn(ctx) -> dict:  # type: ignore[no-untyped-def]
            calls.append(name)
            if fail:
                raise RuntimeError("backend down")
            inputs = [ctx.read(r) for r in ctx.stage.reads] + [ctx.soft(r) for r in ctx.stage.soft_reads]
            for out in inputs:
                if out is not None:
                    (ctx.dir / f"from_{out.name}.txt").write_text((out.dir / "x.txt").read_text())
            (ctx.dir / "x.txt").write_text(f"{name}{ctx.cfg.a if 'a' in ctx.stage.config else ''}")
            return {"n": 1}
        return fn

    return [
        Stage("a", mk("a"), config=("a",)),
        Stage("b", mk("b", fail_b), reads=("a",), fresh_on_change=False),
        Stage("c", mk("c"), config=("b",)),
        Stage("d", mk("d"), reads=("c",) if soft_d else ("b",), soft_reads=("b",) if soft_d else ()),
    ]


def _run(tmp_path: Path, calls: list[str], cfg: Cfg, **kw: object) -> dict[str, object]:
    return {o.name: o for o in run_stages(_layout(tmp_path), _stages(calls, **{k: v for k, v in kw.items()
                                                                              if k in ("fail_b", "soft_d")}),
                                          cfg, log=lambda s: None,
                                          **{k: v for k, v in kw.items() if k not in ("fail_b", "soft_d")})}


def test_rerun_skips_and_change_redoes_downstream_through_chained_keys(tmp_path: Path) -> None:
    calls: list[str] = []
    _run(tmp_path, calls, Cfg())
    assert calls == ["a", "b", "c", "d"]
    calls.clear()
    outs = _run(tmp_path, calls, Cfg())
    assert calls == [] and {o.status for o in outs.values()} == {"skipped"}  # type: ignore[attr-defined]
    _run(tmp_path, calls, Cfg(a=2))
    assert calls == ["a", "b", "d"]  # c reads neither a nor the config key a
    assert (tmp_path / "d" / "from_b.txt").read_text() == "b"
    calls.clear()
    _run(tmp_path, calls, Cfg(a=2, flag=True))  # an undeclared key changes nothing
    assert calls == []


def test_dry_run_names_exactly_what_runs(tmp_path: Path) -> None:
    calls: list[str] = []
    _run(tmp_path, calls, Cfg())
    for cfg in (Cfg(a=3), Cfg(a=3, b=1), Cfg(a=4, b=1)):
        plan = run_stages(_layout(tmp_path), _stages([]), cfg, dry_run=True, log=lambda s: None)
        calls.clear()
        _run(tmp_path, calls, cfg)
        assert [o.name for o in plan if o.status == "planned"] == calls


def test_fresh_on_change_empties_the_folder_but_an_interrupted_stage_resumes(tmp_path: Path) -> None:
    calls: list[str] = []
    _run(tmp_path, calls, Cfg())
    (tmp_path / "a" / "stale.txt").write_text("from another config")
    (tmp_path / "b" / "kept.txt").write_text("record-level provenance")
    _run(tmp_path, calls, Cfg(a=2))
    assert not (tmp_path / "a" / "stale.txt").exists()  # a: fresh_on_change
    assert (tmp_path / "b" / "kept.txt").exists()       # b: keeps its records
    # killed while running under the same key: the partial work stays for the stage to resume
    marker = json.loads((tmp_path / "a" / "_stage.json").read_text())
    (tmp_path / "a" / "_stage.json").write_text(json.dumps({**marker, "status": "running"}))
    (tmp_path / "a" / "partial.txt").write_text("half done")
    calls.clear()
    outs = _run(tmp_path, calls, Cfg(a=2))
    assert calls == ["a"] and outs["a"].reason == "interrupted; resuming"  # type: ignore[attr-defined]
    assert (tmp_path / "a" / "partial.txt").exists()


def test_failed_stage_blocks_dependants_only(tmp_path: Path) -> None:
    calls: list[str] = []
    outs = _run(tmp_path, calls, Cfg(), fail_b=True)
    assert outs["b"].status == "failed" and "backend down" in outs["b"].reason  # type: ignore[attr-defined]
    assert outs["d"].status == "not-run" and outs["c"].status == "done"  # type: ignore[attr-defined]
    calls.clear()
    _run(tmp_path, calls, Cfg())
    assert calls == ["b", "d"]


def test_soft_read_enters_the_key_only_when_it_finished(tmp_path: Path) -> None:
    calls: list[str] = []
    outs = _run(tmp_path, calls, Cfg(), fail_b=True, soft_d=True)
    assert outs["d"].status == "done"  # type: ignore[attr-defined]  # b failed: d runs without it
    assert not (tmp_path / "d" / "from_b.txt").exists()
    calls.clear()
    _run(tmp_path, calls, Cfg(), soft_d=True)  # b succeeds now: d must be redone with b's outputs
    assert calls == ["b", "d"] and (tmp_path / "d" / "from_b.txt").read_text() == "b"


def test_only_from_and_dry_run(tmp_path: Path) -> None:
    calls: list[str] = []
    lines: list[str] = []
    run_stages(_layout(tmp_path), _stages(calls), Cfg(), dry_run=True, log=lines.append)
    assert calls == [] and all("no finished outputs" in ln for ln in lines)
    _run(tmp_path, calls, Cfg(), only="c")
    assert calls == ["c"]
    calls.clear()
    _run(tmp_path, calls, Cfg())
    calls.clear()
    _run(tmp_path, calls, Cfg(), from_stage="b")
    assert calls == ["b", "c", "d"]
    with pytest.raises(ConfigError, match="not a stage"):
        _run(tmp_path, calls, Cfg(), only="zz")


def test_config_errors_name_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="did you mean 'planners'"):
        run_config_from_mapping({"flights": [{"synthetic": {}}], "planers": {}})
    with pytest.raises(ConfigError, match=r"flights\[0\]\.path.*does not exist"):
        run_config_from_mapping({"flights": [{"path": str(tmp_path / "nope")}]})
    with pytest.raises(ConfigError, match="base URL"):
        run_config_from_mapping({"flights": [{"synthetic": {}}],
                                 "planners": {"vlm": {"backend": "openai",
                                                      "config": {"openai": {"base_urls": []}}}}})
    with pytest.raises(ConfigError, match=r"planners\.vlm\.config\.udav\.kk"):
        run_config_from_mapping({"flights": [{"synthetic": {}}],
                                 "planners": {"vlm": {"backend": "openai", "config": {"udav": {"kk": 1}}}}})

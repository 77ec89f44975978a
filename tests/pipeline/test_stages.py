"""The stage engine: skip when up to date, redo what a config change touches, failures recorded."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.config import run_config_from_mapping
from pipeline.stages import Stage, run_stages
from scenes.errors import ConfigError


def _stages(calls: list[str], a_param: int, fail_b: bool = False) -> list[Stage]:
    def mk(name: str, fail: bool = False):
        def fn(out: Path) -> dict:
            calls.append(name)
            if fail:
                raise RuntimeError("backend down")
            (out / "x.txt").write_text(name)
            return {"n": 1}
        return fn

    return [
        Stage("a", (), {"p": a_param}, mk("a")),
        Stage("b", ("a",), {}, mk("b", fail_b)),
        Stage("c", (), {}, mk("c")),
        Stage("d", ("b",), {}, mk("d")),
    ]


def test_rerun_skips_and_change_redoes_downstream(tmp_path: Path) -> None:
    calls: list[str] = []
    run_stages(tmp_path, _stages(calls, 1), log=lambda s: None)
    assert calls == ["a", "b", "c", "d"]
    calls.clear()
    outs = run_stages(tmp_path, _stages(calls, 1), log=lambda s: None)
    assert calls == [] and {o.status for o in outs} == {"skipped"}
    run_stages(tmp_path, _stages(calls, 2), log=lambda s: None)
    assert calls == ["a", "b", "d"]  # c does not read a


def test_failed_stage_blocks_dependants_only(tmp_path: Path) -> None:
    calls: list[str] = []
    outs = {o.name: o for o in run_stages(tmp_path, _stages(calls, 1, fail_b=True), log=lambda s: None)}
    assert outs["b"].status == "failed" and "backend down" in outs["b"].reason
    assert outs["d"].status == "not-run" and outs["c"].status == "done"
    calls.clear()
    run_stages(tmp_path, _stages(calls, 1), log=lambda s: None)
    assert calls == ["b", "d"]


def test_only_from_and_dry_run(tmp_path: Path) -> None:
    calls: list[str] = []
    lines: list[str] = []
    run_stages(tmp_path, _stages(calls, 1), dry_run=True, log=lines.append)
    assert calls == [] and all("no finished outputs" in ln for ln in lines)
    run_stages(tmp_path, _stages(calls, 1), only="c", log=lambda s: None)
    assert calls == ["c"]
    calls.clear()
    run_stages(tmp_path, _stages(calls, 1), log=lambda s: None)
    calls.clear()
    run_stages(tmp_path, _stages(calls, 1), from_stage="b", log=lambda s: None)
    assert calls == ["b", "c", "d"]
    with pytest.raises(ConfigError, match="not a stage"):
        run_stages(tmp_path, _stages(calls, 1), only="zz", log=lambda s: None)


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

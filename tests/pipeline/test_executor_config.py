"""The ``executor`` section without a cluster: its checks, the missing extra, the CLI override,
and that it enters no stage key (so switching executors reruns nothing)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.commands.demo import demo_config_path
from pipeline.commands.run import with_executor
from pipeline.config import load_run_config
from pipeline.executor import ExecutorConfig, LocalExecutor, apply_files, open_executor, snapshot
from pipeline.run import build_stages
from pipeline.stages import expected_keys
from scenes.errors import ConfigError


def _cfg(tmp_path: Path, executor: object) -> Path:
    data = yaml.safe_load(demo_config_path("demo-tiny").read_text())
    data["executor"] = executor
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_bad_executor_value_is_one_line_naming_its_key(tmp_path: Path) -> None:
    for bad, key in (({"kind": "rayy"}, "executor.kind"), ({"kind": "ray", "num_cpus": 0}, "executor.num_cpus"),
                     ({"kind": "ray", "task_gpus": -1}, "executor.task_gpus"), ({"kind": "ray", "nodes": 3}, "nodes")):
        with pytest.raises(ConfigError) as err:
            load_run_config(_cfg(tmp_path, bad))
        assert key in str(err.value) and "\n" not in str(err.value)


def test_ray_without_the_extra_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ConfigError, match=r"pip install 'udav-toolkit\[ray\]'"):
        open_executor(ExecutorConfig(kind="ray"))
    assert isinstance(open_executor(ExecutorConfig()), LocalExecutor)


def test_the_executor_enters_no_stage_key(tmp_path: Path) -> None:
    local = load_run_config(_cfg(tmp_path, {"kind": "local"}))
    args = argparse.Namespace(executor=None, address="10.0.0.5:6379")
    remote = with_executor(local, args)
    assert remote.executor.kind == "ray" and remote.executor.address == "10.0.0.5:6379"
    assert with_executor(local, argparse.Namespace(executor=None, address=None)) is local
    assert expected_keys(build_stages(local), local) == expected_keys(build_stages(remote), remote)


def test_a_tasks_files_come_back_with_its_changes_and_deletions(tmp_path: Path) -> None:
    """The hand-over of a task's scratch folder: new and changed files written, removed ones
    removed, lock files never shipped."""
    from pipeline.executor import _in_scratch

    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)  # empty
    (out / "keep.txt").write_text("same")
    (out / "edit.txt").write_text("old")
    (out / "gone.txt").write_text("x")
    (out / ".out.lock").write_text("")

    def work(item: str, d: Path, progress: bool) -> str:
        assert not progress and (d / "keep.txt").read_text() == "same"  # the task starts from a copy
        (d / "edit.txt").write_text("new")
        (d / "gone.txt").unlink()
        (d / "sub").mkdir()  # files travel, empty folders do not
        (d / "sub" / "made.bin").write_bytes(b"\x00\x01")
        return item.upper()

    summary, written, removed = _in_scratch(work, "s1", snapshot(out))
    assert summary == "S1" and set(written) == {"edit.txt", "sub/made.bin"} and removed == ["gone.txt"]
    apply_files(out, written, removed)
    assert (out / "edit.txt").read_text() == "new" and not (out / "gone.txt").exists()
    assert (out / "sub" / "made.bin").read_bytes() == b"\x00\x01" and (out / "keep.txt").read_text() == "same"

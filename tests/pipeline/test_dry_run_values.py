"""`udav run CONFIG --dry-run` refuses every value the run would refuse later (issue 29, item 7).

Each bad value is one line on stderr naming its full key, exit 1, no traceback; real-flight
problems (too few annotated frames, a PathGuide whose start is its target, a UGV position
outside the image, more test frames than annotated ones) are refused for real flights too.
"""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

import synthetic
from pipeline.cli import main
from pipeline.commands.demo import demo_config_path

Edit = Callable[[dict[str, Any], Path], None]


def _demo() -> dict[str, Any]:
    data = yaml.safe_load(demo_config_path("demo-tiny").read_text(encoding="utf-8"))
    assert isinstance(data, dict)
    return data


def _set(dotted: str, value: Any) -> Edit:
    def edit(cfg: dict[str, Any], _tmp: Path) -> None:
        *head, last = dotted.split(".")
        node = cfg
        for part in head:
            node = node.setdefault(part, {})
        node[last] = value
    return edit


def _flight_test_frames(n: int) -> Edit:
    def edit(cfg: dict[str, Any], _tmp: Path) -> None:
        cfg["flights"][0]["n_test_frames"] = n
    return edit


def _real_flight(tmp: Path, change: Callable[[Path], None] | None = None) -> Path:
    root = synthetic.generate_flight(tmp / "flight", synthetic.SyntheticConfig.tiny(seed=7))
    if change is not None:
        change(root)
    return root


def _with_flight(change: Callable[[Path], None] | None, n_test: int = 2) -> Edit:
    def edit(cfg: dict[str, Any], tmp: Path) -> None:
        root = _real_flight(tmp, change)
        cfg["flights"] = [{"path": str(root), "n_test_frames": n_test}]
    return edit


def _guides(root: Path) -> Any:
    return json.loads((root / "pathguides.json").read_text(encoding="utf-8"))


def _write_guides(root: Path, data: Any) -> None:
    (root / "pathguides.json").write_text(json.dumps(data), encoding="utf-8")


def _frames(data: Any) -> list[dict[str, Any]]:
    """The per-frame entries of pathguides.json, whatever container holds them."""
    frames = data["frames"] if isinstance(data, dict) and "frames" in data else data
    return list(frames.values()) if isinstance(frames, dict) else list(frames)


def _keep_one_annotated(root: Path) -> None:
    data = _guides(root)
    frames = data["frames"] if isinstance(data, dict) and "frames" in data else data
    if isinstance(frames, dict):
        first = next(iter(frames))
        kept: Any = {first: frames[first]}
    else:
        kept = frames[:1]
    if isinstance(data, dict) and "frames" in data:
        data["frames"] = kept
    else:
        data = kept
    _write_guides(root, data)


def _start_is_target(root: Path) -> None:
    data = _guides(root)
    g = _frames(data)[0][0]
    g["target"] = list(g["start"])
    g["waypoints"][-1] = list(g["start"])
    _write_guides(root, data)


def _ugv_outside(root: Path) -> None:
    path = root / "ugv.csv"
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert rows, "the synthetic flight has UGV positions"
    fields = list(rows[0])
    rows[0]["x_px"] = "99999"
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


CASES: list[tuple[str, Edit, str]] = [
    ("block_size_0", _set("split.block_size", 0), "split.block_size"),
    ("block_size_neg", _set("split.block_size", -3), "split.block_size"),
    ("val_fraction_2", _set("split.val_fraction", 2), "split.val_fraction"),
    ("n_test_neg", _flight_test_frames(-1), "flights[0].n_test_frames"),
    ("robot_radius_neg", _set("robot_radius_m", -5), "robot_radius_m"),
    ("classes_missing", _set("classes", "no-such-classes.yaml"), "classes"),
    ("report_queries_neg", _set("report_queries", -1), "report_queries"),
    ("cudav_tau_neg", _set("planners.classical_udav.tau", -0.5), "planners.classical_udav.tau"),
    ("vlm_tau_neg", _set("planners.vlm", {"tau": -1.0}), "planners.vlm.tau"),
    ("real_n_test_too_many", _with_flight(None, n_test=1000), "flights[0].n_test_frames"),
    ("real_one_annotated", _with_flight(_keep_one_annotated), "pathguides.json"),
    ("real_start_is_target", _with_flight(_start_is_target), "pathguides.json"),
    ("real_ugv_outside", _with_flight(_ugv_outside), "ugv.csv"),
]


def _run(tmp_path: Path, edit: Edit | None, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    cfg = _demo()
    cfg["out_dir"] = str(tmp_path / "run")
    if edit is not None:
        edit(cfg, tmp_path)
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False), encoding="utf-8")
    capsys.readouterr()
    rc = main(["run", str(path), "--dry-run"])
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(("edit", "needle"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_dry_run_refuses(tmp_path: Path, capsys: pytest.CaptureFixture[str], edit: Edit,
                         needle: str) -> None:
    rc, err = _run(tmp_path, edit, capsys)
    # tqdm's validation bar ends each redraw with a carriage return: split on those too
    errors = [ln for ln in re.split(r"[\r\n]", err) if "error:" in ln]
    assert rc == 1, err
    assert len(errors) == 1, err
    assert needle in errors[0], errors[0]
    assert "Traceback" not in err


def test_dry_run_accepts_the_demo(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(tmp_path, None, capsys)
    assert rc == 0, err
    assert "error" not in err


def test_dry_run_accepts_a_real_flight(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(tmp_path, _with_flight(None), capsys)
    assert rc == 0, err


def test_large_tau_is_allowed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """u_i is the ellipse radius over the start-target distance, not bounded by 1: tau 1.5 is valid."""
    rc, err = _run(tmp_path, _set("planners.classical_udav", {
        "enabled": True, "k": 4, "k_ref": 3, "taus": [0.05, 1.5], "tau": 1.5}), capsys)
    assert rc == 0, err

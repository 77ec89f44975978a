"""Issue 29 item 4: inputs that used to hang or exhaust memory are refused in one line.

The dangerous probes run the real CLI (:func:`pipeline.cli.main`) in a child process under a
time limit and an address-space limit, so a regression fails here instead of hanging CI or
taking the machine's memory."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from scenes.config import load_mapping
from scenes.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
CHILD = "import sys\nfrom pipeline.cli import main\nsys.exit(main(sys.argv[1:]))\n"
MEM_BYTES = 2_000_000_000


def _limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEM_BYTES, MEM_BYTES))


def run_cli(args: list[str], timeout: float = 30.0, code: str = CHILD) -> tuple[int, str]:
    try:
        proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                              timeout=timeout, preexec_fn=_limit, cwd=REPO)
    except subprocess.TimeoutExpired:
        pytest.fail(f"udav {' '.join(args)} still running after {timeout} s")
    return proc.returncode, proc.stderr


def assert_one_line(rc: int, err: str, *names: str) -> str:
    assert "Traceback" not in err, err
    assert rc in (1, 2), (rc, err)
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


# ---- the link cycle -------------------------------------------------------------------------


def test_link_cycle_is_refused_naming_the_link(tmp_path: Path) -> None:
    from pipeline.inputs import tree_signature

    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "a.jpg").write_bytes(b"x")
    os.symlink(".", tmp_path / "frames" / "loop0")
    os.symlink("..", tmp_path / "frames" / "loop1")
    code = ("import sys\nfrom pipeline.inputs import tree_signature\nfrom scenes.errors import ToolkitError\n"
            "try:\n    tree_signature(sys.argv[1])\nexcept ToolkitError as e:\n"
            "    print('udav run: error:', e, file=sys.stderr)\n    sys.exit(1)\n")
    rc, err = run_cli([str(tmp_path)], timeout=20, code=code)
    line = assert_one_line(rc, err, "loop", "link cycle", "Fix:")
    assert str(tmp_path / "frames") in line
    # a link elsewhere is still followed
    other = tmp_path.parent / (tmp_path.name + "-other")
    other.mkdir()
    (other / "b.jpg").write_bytes(b"yy")
    (tmp_path / "frames" / "loop0").unlink()
    (tmp_path / "frames" / "loop1").unlink()
    os.symlink(other, tmp_path / "frames" / "ext")
    assert [r[0] for r in tree_signature(tmp_path)] == ["frames/a.jpg", "frames/ext/b.jpg"]


# ---- config files ---------------------------------------------------------------------------


def _bomb(levels: int = 9, width: int = 10) -> str:
    lines = ["planners:", "  vlm:", "    config:", f"      l0: &l0 [{', '.join(['lol'] * width)}]"]
    for i in range(1, levels):
        lines.append(f"      l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]")
    return "\n".join(lines) + "\n"


def test_yaml_bomb_is_refused_in_a_child(tmp_path: Path) -> None:
    cfg = tmp_path / "run.yaml"
    cfg.write_text(_bomb())
    rc, err = run_cli(["sample", "--out", str(tmp_path / "f"), "--config", str(cfg)], timeout=20)
    assert_one_line(rc, err, str(cfg), "100,000", "aliases")


@pytest.mark.parametrize(("text", "names"), [
    ("k: " + "[" * 200 + "]" * 200 + "\n", ["64 levels"]),
    ("seed: " + "9" * 5000 + "\n", ["5000 digits", "100 digits"]),
    ("a: &a [1, *a]\n", ["recursive alias"]),
])
def test_config_bounds_in_a_child(tmp_path: Path, text: str, names: list[str]) -> None:
    cfg = tmp_path / "run.yaml"
    cfg.write_text(text)
    rc, err = run_cli(["sample", "--out", str(tmp_path / "f"), "--config", str(cfg)], timeout=20)
    assert_one_line(rc, err, str(cfg), *names)


def test_big_and_non_utf8_config_files(tmp_path: Path) -> None:
    big = tmp_path / "big.yaml"
    big.write_text("unknown_key:\n" + "- 1\n" * 3_000_000)
    rc, err = run_cli(["sample", "--out", str(tmp_path / "f"), "--config", str(big)], timeout=20)
    assert_one_line(rc, err, str(big), "12,000,013 bytes", "1,048,576")
    latin = tmp_path / "latin.yaml"
    latin.write_bytes(b"name: caf\xe9\n")
    with pytest.raises(ConfigError, match="latin.yaml: line 1: not UTF-8 text"):
        load_mapping(latin)


def test_aliases_within_bounds_still_load(tmp_path: Path) -> None:
    cfg = tmp_path / "ok.yaml"
    cfg.write_text("base: &b {x: 1, y: [1, 2]}\nother: *b\nn: 12345\n")
    assert load_mapping(cfg) == {"base": {"x": 1, "y": [1, 2]}, "other": {"x": 1, "y": [1, 2]}, "n": 12345}


def test_read_json_deep_and_huge_int(tmp_path: Path) -> None:
    from scenes.errors import DataFormatError
    from scenes.io import read_json

    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(DataFormatError, match="too deeply"):
        read_json(deep)
    num = tmp_path / "num.json"
    num.write_text("9" * 5000)
    with pytest.raises(DataFormatError, match="num.json: unreadable JSON value"):
        read_json(num)


# ---- numeric options ------------------------------------------------------------------------


def test_fps_1e17_is_refused(tmp_path: Path) -> None:
    from tests.scenes.footage import write_video

    video = write_video(tmp_path / "v.mp4", 4)
    rc, err = run_cli(["ingest", "video", str(video), "--out", str(tmp_path / "D1"), "--fps", "1e17",
                       "--no-progress"], timeout=30)
    assert_one_line(rc, err, "--fps", "1e17", "1000")


def test_fps_1e17_in_the_library_is_refused() -> None:
    from ingest.video import VideoIngestConfig
    from scenes.errors import DataFormatError

    with pytest.raises(DataFormatError, match="0 < fps <= 1000"):
        VideoIngestConfig(fps=1e17)


def test_score_m_2e9_is_refused(tmp_path: Path) -> None:
    from tests.eval.conftest import make_dataset

    refs, preds = make_dataset(tmp_path, n_frames=2)
    rc, err = run_cli(["score", "--predictions", str(preds), "--references", str(refs),
                       "--out", str(tmp_path / "s"), "--m", "2000000000"], timeout=30)
    assert_one_line(rc, err, "--m", "2000000000", "3..4096")


@pytest.mark.parametrize(("opt", "value", "span"), [
    ("--width", "100000", "64..3840"), ("--seed", "-1", "0..4294967295"),
    ("--height", "0", "64..2160"), ("--frames", "1000000000", "2..2000"),
])
def test_sample_options_are_refused(tmp_path: Path, opt: str, value: str, span: str) -> None:
    rc, err = run_cli(["sample", "--out", str(tmp_path / "f"), "--tiny", opt, value], timeout=30)
    assert rc == 2
    assert_one_line(rc, err, opt, value, span)


def test_sample_config_width_is_refused(tmp_path: Path) -> None:
    cfg = tmp_path / "s.yaml"
    cfg.write_text("width: 100000\n")
    rc, err = run_cli(["sample", "--out", str(tmp_path / "f"), "--config", str(cfg)], timeout=30)
    assert_one_line(rc, err, str(cfg), "'width'", "64..3840")

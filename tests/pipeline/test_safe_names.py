"""Issue 29, items 2 and 3: names never write outside the output, and a wrong PathGuide pattern
never wipes a flight's PathGuides. Every case goes through the real CLI: exit 1 with one line
naming the key or file, no traceback, and nothing written outside the output."""

from __future__ import annotations

import base64
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import pytest
import yaml

from pipeline.cli import main
from pipeline.commands.demo import demo_config_path
from scenes.errors import ConfigError, DataFormatError
from scenes.names import check_name
from scenes.pathguides import read_pathguides
from tests.eval.conftest import make_dataset
from tests.scenes.footage import (
    FRAME_H,
    FRAME_W,
    annotation_shapes,
    camera_offset,
    ground_image,
    labelme_json,
)

Snapshot = dict[str, bytes | None]


def snapshot(root: Path, *skip: Path) -> Snapshot:
    """Every path under ``root`` (folders: None, files: their bytes), without ``skip`` (the
    outputs, whose contents the command may change) and the lock files beside them."""
    skipped = {p.absolute() for p in skip}
    locks = {p.parent.absolute() / f".{p.name}.lock" for p in skip}
    out: Snapshot = {}

    def walk(d: Path) -> None:
        for p in sorted(d.iterdir()):
            if p.absolute() in skipped or p.absolute() in locks:
                continue
            rel = str(p.relative_to(root))
            if p.is_dir() and not p.is_symlink():
                out[rel] = None
                walk(p)
            else:
                out[rel] = p.read_bytes()

    walk(root)
    return out


def refused(argv: list[str], capsys: pytest.CaptureFixture[str], root: Path, *outputs: Path,
            expect: tuple[str, ...], code: int = 1, lines: int = 1) -> str:
    """Run ``udav argv``: it exits ``code`` with one line (``lines``: a LabelMe ingest lists each
    bad entry on a line of its own) holding ``expect``, and changes nothing under ``root`` outside
    ``outputs``."""
    capsys.readouterr()
    before = snapshot(root, *outputs)
    rc = main(argv)
    after = snapshot(root, *outputs)
    err = capsys.readouterr().err
    assert rc == code, err
    assert err.count("\n") == lines and "Traceback" not in err, err
    for text in expect:
        assert text in err, err
    assert after == before, sorted(set(after) ^ set(before)) or "a file's contents changed"
    return err


# ----------------------------------------------------------------------------- the rule

@pytest.mark.parametrize("good", ["D1", "S1", "demo-tiny", "zeroshot", "flight_2024-05-01", "run.v2",
                                  "Dämmerung 1"])
def test_plain_names_pass(good: str) -> None:
    assert check_name(good, "flight name", key="name") == good


@pytest.mark.parametrize("bad", ["", " D1", "..", ".", "../x", "a/b", "a\\b", "/abs", ".hidden",
                                 "a\nb", "a\x00b", "x" * 101, 3, None])
def test_unsafe_names_are_one_line_naming_key_or_file(bad: object) -> None:
    with pytest.raises(ConfigError) as err:
        check_name(bad, "flight name", key="flights[0].name", path="run.yaml")
    text = str(err.value)
    assert text.startswith("run.yaml: key 'flights[0].name': flight name ") and "Fix:" in text
    assert "\n" not in text
    with pytest.raises(DataFormatError) as err2:
        check_name(bad, "flight name", path="F/flight.json")
    assert str(err2.value).startswith("F/flight.json: flight name ")


# ----------------------------------------------------------------------------- run config flights

def _run_config(folder: Path, flights: list[dict[str, object]]) -> Path:
    data = yaml.safe_load(demo_config_path("demo-tiny").read_text())
    data["out_dir"] = str(folder / "runs" / "r")
    data["flights"] = flights
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("name", ["../../../../ESCAPED", "ABSOLUTE", ".."])
@pytest.mark.parametrize("only", [["--dry-run"], ["--only", "data"]])
def test_a_config_flight_name_that_is_a_path_is_refused_at_load(name: str, only: list[str], tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    if name == "ABSOLUTE":
        name = str(tmp_path / "w" / "ABSOLUTE")
    cfg = _run_config(tmp_path / "w" / "cfg", [{"name": name, "n_test_frames": 2,
                                                "synthetic": {"seed": 7, "tiny": True}}])
    out = tmp_path / "w" / "cfg" / "runs" / "r"
    err = refused(["run", str(cfg), *only], capsys, tmp_path, out,
                  expect=(str(cfg), "key 'flights[0].name'", repr(name), "Fix:"))
    assert "not a safe name" in err
    assert not (tmp_path / "w" / "ESCAPED").exists() and not (tmp_path / "w" / "ABSOLUTE").exists()


def _flight_named(sample_flight: Path, folder: Path, name: str) -> Path:
    flight = folder / "F"
    shutil.copytree(sample_flight, flight)
    meta = json.loads((flight / "flight.json").read_text())
    meta["name"] = name
    (flight / "flight.json").write_text(json.dumps(meta))
    return flight


def test_a_flight_json_name_of_dotdot_is_refused_by_run_register_and_costmap(
        sample_flight: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = tmp_path / "w"
    flight = _flight_named(sample_flight, w, "..")
    where = str(flight / "flight.json")
    cfg = _run_config(w / "cfg", [{"path": str(flight), "n_test_frames": 2}])
    refused(["run", str(cfg), "--dry-run"], capsys, tmp_path, w / "cfg" / "runs" / "r",
            expect=(where, "'..'", "Fix:"))
    out = w / "out"
    refused(["costmap", "--flight", str(flight), "--from", "labels", "--out", str(out)], capsys, tmp_path, out,
            expect=(where, "'..'"))
    refused(["register", "--sequence", str(flight), "--out", str(out), "--quiet"], capsys, tmp_path, out,
            expect=(where, "'..'"))
    # a name given in the config does not make a bad flight.json name acceptable to the stages,
    # but the config's own name is what the run uses: it is checked too
    cfg2 = _run_config(w / "cfg2", [{"path": str(flight), "name": "D1/x", "n_test_frames": 2}])
    refused(["run", str(cfg2), "--dry-run"], capsys, tmp_path, w / "cfg2" / "runs" / "r",
            expect=("key 'flights[0].name'", "'D1/x'"))


# ----------------------------------------------------------------------------- tables

@pytest.mark.parametrize("name", ["../../../OUTSIDE", "ABSOLUTE", "..", "a/b"])
def test_a_table_name_that_is_a_path_is_refused(name: str, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    w = tmp_path / "w"
    w.mkdir()
    refs, preds = make_dataset(w)
    scores = w / "scores"
    assert main(["score", "--predictions", str(preds), "--references", str(refs), "--out", str(scores),
                 "--m", "16"]) == 0
    if name == "ABSOLUTE":
        name = str(w / "ABSOLUTE")
    out = w / "a" / "b" / "tables"
    refused(["tables", "--scores", str(scores), "--table", "summary", "--out", str(out), "--name", name],
            capsys, tmp_path, out, expect=("key '--name'", repr(name), "Fix:"))
    assert main(["tables", "--scores", str(scores), "--table", "summary", "--out", str(out),
                 "--name", "summary-v2"]) == 0  # a plain name still works
    assert (out / "summary-v2.md").is_file()


# ----------------------------------------------------------------------------- LabelMe ingest

def _images(folder: Path, n: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    ground = ground_image()
    for i in range(n):
        x0, y0 = (int(v) for v in camera_offset(i))
        cv2.imwrite(str(folder / f"f{i:06d}.jpg"), ground[y0:y0 + FRAME_H, x0:x0 + FRAME_W])


def _labelme(folder: Path, n: int, image_path: Callable[[int], str], guided: tuple[int, ...]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        (folder / f"f{i:06d}.json").write_text(
            labelme_json(image_path(i), annotation_shapes(i, guide=i in guided)))
    return folder


@pytest.mark.parametrize("where", ["absolute", "dotdot"])
def test_labelme_images_outside_the_folder_do_not_become_a_new_flight(
        where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = tmp_path / "w"
    _images(w / "elsewhere", 3)
    if where == "absolute":
        lm = _labelme(w / "lm", 3, lambda i: str(w / "elsewhere" / f"f{i:06d}.jpg"), (0,))
    else:
        lm = _labelme(w / "lm", 3, lambda i: f"../elsewhere/f{i:06d}.jpg", (0,))
    out = w / "NEW"
    refused(["ingest", "labelme", str(lm), "--out", str(out)], capsys, tmp_path, out,
            expect=(str(lm / "f000000.json"), "outside the LabelMe folder", "Fix:"), lines=1 + 3)
    assert not (out / "frames.csv").exists()


def _flight_with_guides(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[Path, Path]:
    lm = tmp_path / "w" / "lm"
    _images(lm, 10)
    _labelme(lm, 10, lambda i: f"f{i:06d}.jpg", tuple(range(10)))
    flight = tmp_path / "w" / "FLIGHT"
    assert main(["ingest", "labelme", str(lm), "--out", str(flight), "--name", "LM"]) == 0
    assert sum(len(g) for g in read_pathguides(flight / "pathguides.json").values()) == 20
    capsys.readouterr()
    return lm, flight


@pytest.mark.parametrize("pattern, expect", [
    ("pg_{index}{", "'{'"),
    ("(pg[{index}]", "regular expression"),
    ("pg_index", "{index}"),
    ("PG{index}", "would replace the 20 PathGuide(s)"),  # valid, but not the labels used
])
def test_a_wrong_pathguide_pattern_never_wipes_the_guides(pattern: str, expect: str, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    lm, flight = _flight_with_guides(tmp_path, capsys)
    # the whole tree is the snapshot: the flight's pathguides.json and labels/ must not change either
    refused(["ingest", "labelme", str(lm), "--out", str(flight), "--pathguide-pattern", pattern],
            capsys, tmp_path, expect=(repr(pattern), expect, "Fix:", "pathguide_{index}"))
    assert sum(len(g) for g in read_pathguides(flight / "pathguides.json").values()) == 20


def test_an_outside_imagepath_with_embedded_image_data_uses_the_embedded_image(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = tmp_path / "w"
    _images(w / "elsewhere", 1)
    data = (w / "elsewhere" / "f000000.jpg").read_bytes()
    (w / "elsewhere" / "f000000.jpg").write_bytes(b"not an image")  # were it read, ingest would fail
    lm = _labelme(w / "lm", 1, lambda i: "../elsewhere/f000000.jpg", (0,))
    doc = json.loads((lm / "f000000.json").read_text())
    doc["imageData"] = base64.b64encode(data).decode()
    (lm / "f000000.json").write_text(json.dumps(doc))
    assert main(["ingest", "labelme", str(lm), "--out", str(w / "NEW"), "--name", "LM"]) == 0, \
        capsys.readouterr().err
    assert [p.read_bytes() for p in (w / "NEW" / "frames").iterdir()] == [data]

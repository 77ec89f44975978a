"""`udav register` outside `udav run`: a link is reused only while both of its frames'
signatures (path, size, mtime) are unchanged, and a result with fewer pairs does not
replace an existing ``homographies.json`` without ``--force`` (issue 29, item 5)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from registration.geometry import compose, corner_error_px, invert
from scenes.images import write_rgb
from tests.registration.test_chain import H as FH
from tests.registration.test_chain import W as FW
from tests.registration.test_chain import make_sequence

ARGS = ["--quiet"]
N = 6
CHANGED = "f03"


def _flight(texture: np.ndarray, root: Path, n: int = N) -> tuple[list[str], dict[str, np.ndarray]]:
    """A minimal flight folder (flight.json, frames.csv, frames/*.png); truth: H_tex_from_frame."""
    ids, imgs, truth = make_sequence(texture, n, step=15.0)
    (root / "frames").mkdir(parents=True)
    for fid in ids:
        write_rgb(root / "frames" / f"{fid}.png", imgs[fid])
    (root / "flight.json").write_text(json.dumps({"name": "reuse"}))
    _frames_csv(root, ids)
    return ids, truth


def _frames_csv(root: Path, ids: list[str]) -> None:
    rows = ["frame_id,file,timestamp_s"] + [f"{fid},{fid}.png,{k}" for k, fid in enumerate(ids)]
    (root / "frames.csv").write_text("\n".join(rows) + "\n")


def _register(flight: Path, out: Path, *extra: str) -> int:
    from pipeline.cli import main

    return main(["register", "--sequence", str(flight), "--out", str(out), *ARGS, *extra])


def _links(out: Path) -> dict[str, dict]:
    doc = json.loads((out / "homographies.json").read_text())
    return {f"{lk['kind']}:{lk['ref_frame']}->{lk['cur_frame']}": lk for lk in doc["pairs"] + doc["links"]}


@pytest.fixture
def computed(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Keys of the links registered anew (appended to the link log), not reused."""
    import registration.store as store

    keys: list[str] = []
    original = store.LinkLog.append

    def spy(self: store.LinkLog, link) -> None:  # type: ignore[no-untyped-def]
        keys.append(link.key)
        original(self, link)

    monkeypatch.setattr(store.LinkLog, "append", spy)
    return keys


def test_a_replaced_frame_is_registered_anew_and_the_others_reused(texture: np.ndarray, tmp_path: Path,
                                                                   computed: list[str]) -> None:
    flight, out = tmp_path / "flight", tmp_path / "reg"
    ids, truth = _flight(texture, flight)
    assert _register(flight, out) == 0
    before = _links(out)
    computed.clear()
    # the same name, another view: frame f03 of a flight flying faster (different bytes and size)
    _, other, other_truth = make_sequence(texture, N, step=19.0)
    png = flight / "frames" / f"{CHANGED}.png"
    old_size = png.stat().st_size
    write_rgb(png, other[CHANGED])
    assert png.stat().st_size != old_size
    assert _register(flight, out) == 0
    after = _links(out)
    touching = {k for k, lk in after.items() if CHANGED in (lk["ref_frame"], lk["cur_frame"])}
    assert touching and touching <= set(computed), "a link of the replaced frame came from the cache"
    untouched = {k for k in after if k not in touching and k in before}
    assert untouched and not untouched & set(computed), "links of unchanged frames were registered again"
    doc = json.loads((out / "homographies.json").read_text())
    assert doc["meta"]["reused_links"] == len(after) - len(set(computed))
    # the recomputed homography is the new frame's, not the stale one
    key = f"consecutive:f02->{CHANGED}"
    new_H, old_H = np.asarray(after[key]["H_ref_from_cur"]), np.asarray(before[key]["H_ref_from_cur"])
    want = compose(invert(truth["f02"]), other_truth[CHANGED])
    assert after[key]["status"] == "ok"
    assert corner_error_px(new_H, want, FW, FH) < 0.5
    assert corner_error_px(old_H, want, FW, FH) > 5.0


@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_a_broken_frame_is_never_an_ok_from_the_cache(texture: np.ndarray, tmp_path: Path, damage: str,
                                                      computed: list[str], capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    flight, out = tmp_path / "flight", tmp_path / "reg"
    _flight(texture, flight)
    assert _register(flight, out) == 0
    computed.clear()
    capsys.readouterr()
    png = flight / "frames" / f"{CHANGED}.png"
    data = png.read_bytes()
    png.write_bytes(b"" if damage == "empty" else data[: len(data) // 3])
    rc = _register(flight, out)
    if rc == 1:  # refused: one line
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and CHANGED in err, err
        return
    assert rc == 0
    after = _links(out)
    for key in (f"consecutive:f02->{CHANGED}", f"consecutive:{CHANGED}->f04"):
        assert key in computed, f"{key} was reused from the cache"
        assert after[key]["status"] == "failed" and after[key]["reason"], after[key]


def test_a_shorter_flight_does_not_replace_a_good_result_without_force(texture: np.ndarray, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    flight, out = tmp_path / "flight", tmp_path / "reg"
    ids, _ = _flight(texture, flight)
    assert _register(flight, out) == 0
    good = (out / "homographies.json").read_bytes()
    assert len(json.loads(good)["pairs"]) == N - 1
    capsys.readouterr()
    _frames_csv(flight, ids[:1])  # a one-frame flight
    assert _register(flight, out) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "homographies.json" in err and str(N - 1) in err and " 0 " in err and "--force" in err, err
    assert (out / "homographies.json").read_bytes() == good
    assert _register(flight, out, "--force") == 0
    assert json.loads((out / "homographies.json").read_text())["pairs"] == []

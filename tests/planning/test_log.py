"""The predictions log (planning/log.py), its output lock (scenes/locks.py) and file modes."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from planning.log import PredictionLog
from scenes.errors import DataFormatError, OutputLockedError
from scenes.io import atomic_write_text
from scenes.locks import lock_path, output_lock
from scenes.records import PredictionRecord

ROOT = Path(__file__).resolve().parents[2]


def rec(i: int, method: str = "astar", producer: str = "h1", ok: bool = True) -> PredictionRecord:
    """A record of query F/frame00i/1; ok ones carry a 3-point path, others a reason."""
    qid = f"F/frame{i:03d}/1"
    if ok:
        wp = np.array([[0.0, 0.0], [float(i), 1.0], [10.0, 10.0]])
        return PredictionRecord(qid, method, "ok", None, wp, producer={"hash": producer})
    return PredictionRecord(qid, method, "unreachable", "no path", None, producer={"hash": producer})


def key(i: int, method: str = "astar") -> tuple[str, str]:
    return (f"F/frame{i:03d}/1", method)


def file_keys(path: Path) -> list[tuple[str, str]]:
    """(query_id, method) of every line of the file, in file order."""
    lines = path.read_text(encoding="utf-8").splitlines()
    return [(json.loads(s)["query_id"], json.loads(s)["method"]) for s in lines]


def write_lines(path: Path, records: list[PredictionRecord]) -> None:
    path.write_text("".join(json.dumps(r.to_json()) + "\n" for r in records), encoding="utf-8")


# ------------------------------------------------------------------ append / read back

def test_append_and_reopen_reads_records_back(tmp_path: Path):
    """Appended records are on disk and come back, equal, on reopening."""
    out = tmp_path / "sub" / "pred.jsonl"
    with PredictionLog(out) as log:
        assert len(log) == 0 and log.records() == []
        assert log.append([rec(1), rec(2, ok=False)]) == 2
        assert log.append([rec(3, "qwen_det")]) == 1
        assert log.append([]) == 0
    assert file_keys(out) == [key(1), key(2), key(3, "qwen_det")]
    with PredictionLog(out) as log:
        assert len(log) == 3 and key(2) in log and key(9) not in log
        got = log.get(key(1))
        assert got is not None and got.status == "ok" and got.producer == {"hash": "h1"}
        np.testing.assert_array_equal(got.waypoints, rec(1).waypoints)
        bad = log.get(key(2))
        assert bad is not None and bad.status == "unreachable" and bad.reason == "no path"
        assert bad.waypoints is None
        assert [(r.query_id, r.method) for r in log.records()] == [key(1), key(2),
                                                                  key(3, "qwen_det")]
        assert log.repaired is False


def test_append_existing_key_raises(tmp_path: Path):
    """A key the file already holds (also after reopening) is refused; the file is unchanged."""
    out = tmp_path / "p.jsonl"
    with PredictionLog(out) as log:
        log.append([rec(1)])
        with pytest.raises(DataFormatError, match="already in the file"):
            log.append([rec(1, producer="other")])
    before = out.read_bytes()
    with PredictionLog(out) as log:
        with pytest.raises(DataFormatError):
            log.append([rec(2), rec(1)])
        assert key(2) not in log  # the whole batch is refused
    assert out.read_bytes() == before


def test_duplicate_keys_inside_one_batch_raise(tmp_path: Path):
    """Two records of one key in a batch are refused before anything is written."""
    out = tmp_path / "p.jsonl"
    with PredictionLog(out) as log:
        with pytest.raises(DataFormatError, match="already in the file"):
            log.append([rec(1), rec(1, producer="h2")])
        assert len(log) == 0
    assert not out.exists() or out.read_text() == ""


def test_same_query_other_method_is_a_different_key(tmp_path: Path):
    """Keys are (query_id, method): one query may have one record per method."""
    out = tmp_path / "p.jsonl"
    with PredictionLog(out) as log:
        log.append([rec(1, "astar"), rec(1, "qwen_det"), rec(1, "qwen_udav_tau0.60")])
    with PredictionLog(out) as log:
        assert len(log) == 3


# ------------------------------------------------------------------ torn last line

def test_torn_last_line_is_truncated_on_open(tmp_path: Path):
    """A last line without newline is cut off; the complete lines stay and the file ends in \\n."""
    out = tmp_path / "p.jsonl"
    write_lines(out, [rec(1), rec(2)])
    complete = out.read_bytes()
    torn = json.dumps(rec(3).to_json())[:25]
    out.write_bytes(complete + torn.encode())
    with PredictionLog(out) as log:
        assert log.repaired is True
        assert [(r.query_id, r.method) for r in log.records()] == [key(1), key(2)]
        stats = log.reconcile({key(1): "h1", key(2): "h1"})
        assert stats.repaired is True and stats.as_dict()["torn_line_repaired"] is True
    assert out.read_bytes() == complete
    assert out.read_bytes().endswith(b"\n")
    with PredictionLog(out) as log:  # nothing left to repair
        assert log.repaired is False and len(log) == 2


def test_complete_last_record_without_newline_is_kept(tmp_path: Path):
    """A whole record that only lacks its final newline (a file written by hand) is not torn."""
    out = tmp_path / "p.jsonl"
    out.write_text(json.dumps(rec(1).to_json()) + "\n" + json.dumps(rec(2).to_json()))
    with PredictionLog(out) as log:
        assert len(log) == 2 and log.repaired is False
    assert out.read_text().endswith("\n") and len(out.read_text().splitlines()) == 2


def test_only_line_torn_leaves_an_empty_file(tmp_path: Path):
    """When the only line is torn the file becomes empty (and is not parsed)."""
    out = tmp_path / "p.jsonl"
    out.write_text('{"query_id": "F/frame001/1", "meth')
    with PredictionLog(out) as log:
        assert log.repaired is True and len(log) == 0
        log.append([rec(1)])
    assert file_keys(out) == [key(1)]


def test_malformed_complete_line_is_an_error_with_its_line(tmp_path: Path):
    """A broken line that does end in a newline is not 'torn': it is reported, not dropped."""
    out = tmp_path / "p.jsonl"
    out.write_text(json.dumps(rec(1).to_json()) + "\n{not json\n")
    with pytest.raises(DataFormatError) as err:
        PredictionLog(out).__enter__()
    assert err.value.line == 2 and f"{out}:2:" in str(err.value)
    with output_lock(out):  # the failed open released its lock
        pass


# ------------------------------------------------------------------ reconcile

def test_reconcile_drops_stale_records(tmp_path: Path):
    """Records with another producer hash are dropped, counted and gone from the file."""
    out = tmp_path / "p.jsonl"
    with PredictionLog(out) as log:
        log.append([rec(1, producer="old"), rec(2), rec(3, producer="old"), rec(4)])
    expected = {key(1): "h1", key(2): "h1", key(3): "h1"}
    with PredictionLog(out) as log:
        stats = log.reconcile(expected)
        assert (stats.kept, stats.stale, stats.unlisted) == (1, 2, 0)
        assert key(1) not in log and key(3) not in log
        assert key(2) in log and key(4) in log  # unlisted records kept by default
    assert file_keys(out) == [key(2), key(4)]
    with PredictionLog(out) as log:  # stale records can be redone
        log.append([rec(1), rec(3)])
        stats = log.reconcile(expected)
        assert (stats.kept, stats.stale, stats.unlisted) == (3, 0, 0)


def test_reconcile_drop_unlisted(tmp_path: Path):
    """drop_unlisted=True also removes keys not in expected; False keeps them."""
    out = tmp_path / "p.jsonl"
    with PredictionLog(out) as log:
        log.append([rec(1), rec(2), rec(3), rec(1, "qwen_det")])
    expected = {key(1): "h1", key(3): "h1"}
    with PredictionLog(out) as log:
        stats = log.reconcile(expected, drop_unlisted=False)
        assert (stats.kept, stats.stale, stats.unlisted) == (2, 0, 0)
        assert len(log) == 4
    assert len(file_keys(out)) == 4
    with PredictionLog(out) as log:
        stats = log.reconcile(expected, drop_unlisted=True)
        assert (stats.kept, stats.stale, stats.unlisted) == (2, 0, 2)
        assert set(r.query_id for r in log.records()) == {key(1)[0], key(3)[0]}
        assert stats.as_dict() == {"kept": 2, "stale": 0, "unlisted": 2, "torn_line_repaired": False}
    assert file_keys(out) == [key(1), key(3)]


def test_reconcile_without_changes_leaves_the_file_alone(tmp_path: Path):
    """No stale or unlisted record: the file is not rewritten (same inode, same bytes)."""
    out = tmp_path / "p.jsonl"
    with PredictionLog(out) as log:
        log.append([rec(1), rec(2)])
    before, inode = out.read_bytes(), out.stat().st_ino
    with PredictionLog(out) as log:
        stats = log.reconcile({key(1): "h1", key(2): "h1", key(5): "h1"}, drop_unlisted=True)
        assert (stats.kept, stats.stale, stats.unlisted) == (2, 0, 0)
    assert out.read_bytes() == before and out.stat().st_ino == inode


def test_record_without_producer_is_stale(tmp_path: Path):
    """A hand-written record with no producer hash never matches a current hash."""
    out = tmp_path / "p.jsonl"
    obj = rec(1).to_json()
    del obj["producer"]
    out.write_text(json.dumps(obj) + "\n")
    with PredictionLog(out) as log:
        assert log.reconcile({key(1): "h1"}).stale == 1
        assert len(log) == 0


# ------------------------------------------------------------------ compact

def test_compact_rewrites_in_the_given_order(tmp_path: Path):
    """Keys of order first in that order, the others after in file order."""
    out = tmp_path / "p.jsonl"
    with PredictionLog(out) as log:
        log.append([rec(1), rec(2), rec(3), rec(4), rec(5)])
        log.compact([key(4), key(2), key(9)])  # key(9) is not in the file: ignored
        assert [(r.query_id, r.method) for r in log.records()] == [key(4), key(2), key(1), key(3),
                                                                  key(5)]
    assert file_keys(out) == [key(4), key(2), key(1), key(3), key(5)]
    with PredictionLog(out) as log:
        assert len(log) == 5
        got = log.get(key(4))
        assert got is not None
        np.testing.assert_array_equal(got.waypoints, rec(4).waypoints)


def test_compact_equal_order_is_a_fresh_file(tmp_path: Path):
    """A log appended out of order and compacted equals one written in order."""
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    order = [key(i) for i in (1, 2, 3)]
    with PredictionLog(a) as log:
        log.append([rec(3)])
        log.append([rec(1), rec(2)])
        log.compact(order)
    with PredictionLog(b) as log:
        log.append([rec(1), rec(2), rec(3)])
        log.compact(order)
    assert a.read_bytes() == b.read_bytes()


def test_compact_on_missing_file_creates_it_empty(tmp_path: Path):
    """A log with no records still leaves a (empty) file after compact."""
    out = tmp_path / "new" / "p.jsonl"
    with PredictionLog(out) as log:
        assert not out.exists()
        log.compact([key(1)])
    assert out.is_file() and out.read_bytes() == b""


# ------------------------------------------------------------------ misuse and bad files

def test_use_outside_with_block_raises(tmp_path: Path):
    """reconcile/append/compact need the log to be open (and locked)."""
    log = PredictionLog(tmp_path / "p.jsonl")
    with pytest.raises(RuntimeError, match="not open"):
        log.append([rec(1)])
    with pytest.raises(RuntimeError, match="not open"):
        log.reconcile({})
    with pytest.raises(RuntimeError, match="not open"):
        log.compact()
    with log:
        log.append([rec(1)])
    with pytest.raises(RuntimeError, match="not open"):
        log.append([rec(2)])
    assert file_keys(tmp_path / "p.jsonl") == [key(1)]


def test_duplicated_key_in_file_names_the_line(tmp_path: Path):
    """A file holding one (query_id, method) twice is an error naming both lines."""
    out = tmp_path / "p.jsonl"
    write_lines(out, [rec(1), rec(2), rec(1, producer="h2")])
    with pytest.raises(DataFormatError) as err:
        with PredictionLog(out):
            pass
    msg = str(err.value)
    assert err.value.line == 3 and f"{out}:3:" in msg and "line 1" in msg
    assert "F/frame001/1" in msg and "astar" in msg


def test_invalid_record_in_file_is_an_error(tmp_path: Path):
    """A line that breaks the record schema (ok without waypoints) is refused with its line."""
    out = tmp_path / "p.jsonl"
    obj = rec(1).to_json()
    obj["waypoints"] = None
    out.write_text(json.dumps(rec(2).to_json()) + "\n" + json.dumps(obj) + "\n")
    with pytest.raises(DataFormatError) as err:
        PredictionLog(out).__enter__()
    assert err.value.line == 2


def test_output_path_that_is_a_folder(tmp_path: Path):
    """A folder as the output file is one clear DataFormatError."""
    folder = tmp_path / "pred.jsonl"
    folder.mkdir()
    with pytest.raises(DataFormatError, match="is a folder"):
        PredictionLog(folder).__enter__()


def test_output_below_a_file(tmp_path: Path):
    """An output whose 'folder' is a file is refused."""
    (tmp_path / "afile").write_text("x")
    with pytest.raises(DataFormatError, match="is a file"):
        PredictionLog(tmp_path / "afile" / "p.jsonl").__enter__()


# ------------------------------------------------------------------ locking

HOLDER = textwrap.dedent("""
    import sys, time
    from scenes.locks import output_lock
    with output_lock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(120)
""")


@pytest.fixture()
def holder(tmp_path: Path):
    """Start a child that holds output_lock(path); yields (path, process)."""
    out = tmp_path / "p.jsonl"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        if line.strip() != "locked":
            proc.kill()
            pytest.fail(f"lock holder did not start: {line!r} {proc.stderr.read() if proc.stderr else ''}")
        yield out, proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        for fh in (proc.stdout, proc.stderr):
            if fh is not None:
                fh.close()


def test_second_writer_gets_the_holders_pid(holder):
    """While a child holds the lock, opening the log or the lock here fails naming its PID;
    once the child is killed with SIGKILL the lock can be taken again."""
    out, proc = holder
    with pytest.raises(OutputLockedError) as err:
        PredictionLog(out).__enter__()
    assert str(proc.pid) in str(err.value) and str(out) in str(err.value)
    with pytest.raises(OutputLockedError, match=str(proc.pid)):
        with output_lock(out):
            pass
    assert lock_path(out) == out.parent / ".p.jsonl.lock"
    assert lock_path(out).read_text().strip() == str(proc.pid)

    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    with PredictionLog(out) as log:
        log.append([rec(1)])
        assert lock_path(out).read_text().strip() == str(os.getpid())
    with output_lock(out) as p:
        assert p == lock_path(out)
    assert file_keys(out) == [key(1)]


def test_lock_is_released_after_the_block(tmp_path: Path):
    """Two opens one after the other in one process both succeed; nested ones do not."""
    out = tmp_path / "p.jsonl"
    with PredictionLog(out) as log:
        log.append([rec(1)])
        with pytest.raises(OutputLockedError, match=str(os.getpid())):
            PredictionLog(out).__enter__()
    with PredictionLog(out) as log:
        assert len(log) == 1


def test_lock_path_of_a_folder(tmp_path: Path):
    """A folder's lock sits beside it, so the folder holds only what the command writes."""
    out = tmp_path / "run"
    out.mkdir()
    assert lock_path(out) == tmp_path / ".run.lock"
    with output_lock(out) as p:
        assert p == tmp_path / ".run.lock" and p.is_file() and list(out.iterdir()) == []


# ------------------------------------------------------------------ file modes

@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_write_uses_the_umask_mode(tmp_path: Path, mask: int, mode: int):
    """atomic_write_text gives new files the mode open() would (not mkstemp's 0600)."""
    old = os.umask(mask)
    try:
        p = atomic_write_text(tmp_path / f"f{mask:o}.txt", "hello\n")
        out = tmp_path / f"p{mask:o}.jsonl"
        with PredictionLog(out) as log:  # compact rewrites through atomic_write_text
            log.compact()
    finally:
        os.umask(old)
    assert p.read_text() == "hello\n"
    assert stat.S_IMODE(p.stat().st_mode) == mode
    assert stat.S_IMODE(out.stat().st_mode) == mode
    assert not list(tmp_path.glob(".*.tmp"))

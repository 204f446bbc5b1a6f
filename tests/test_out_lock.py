"""Issue 27 item 7 (one writer per run) and issue 24 item 8 (output folders): the lock on
``--out`` and the order validate, estimate and refuse, create, lock.

The references are the operating system's own records: a process that is alive or not
(``os.kill(pid, 0)``), file mtimes, the files a folder holds; no wall-clock limits."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jaxfid.cli import main
from jaxfid.studies import lock as lk
from hang import HANG_S

ROOT = Path(__file__).resolve().parents[1]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid  # reaped: no such process now (pid reuse within the test is vanishingly rare)


def _write_lock(folder: Path, **rec):
    (folder / lk.LOCK_NAME).write_text(json.dumps({"started": time.time(), "command": "jaxfid sweep", **rec}))


def test_lock_refuses_a_live_holder_and_releases(tmp_path):
    with lk.out_lock(tmp_path, command="jaxfid test"):
        rec = lk.read_lock(tmp_path)
        assert rec["pid"] == os.getpid() and rec["host"] == socket.gethostname() and rec["command"] == "jaxfid test"
        with lk.out_lock(tmp_path):  # the same process: re-entrant, not a rival
            pass
        assert lk.read_lock(tmp_path) is not None
    assert lk.read_lock(tmp_path) is None
    # another live process on this host (the test's parent) holds a lock: refused, naming it
    _write_lock(tmp_path, host=socket.gethostname(), pid=os.getppid(), run="other")
    with pytest.raises(lk.FolderLocked, match=f"pid {os.getppid()}"):
        with lk.out_lock(tmp_path):
            pass
    assert json.loads((tmp_path / lk.LOCK_NAME).read_text())["pid"] == os.getppid()  # left alone


def test_stale_locks_are_taken_over(tmp_path):
    # same host, dead pid: stale at once
    _write_lock(tmp_path, host=socket.gethostname(), pid=_dead_pid(), run="old")
    with pytest.warns(UserWarning, match="no longer running"):
        with lk.out_lock(tmp_path):
            assert lk.read_lock(tmp_path)["pid"] == os.getpid()
    # another host, fresh heartbeat: refused (its pid cannot be checked from here)
    _write_lock(tmp_path, host="elsewhere.invalid", pid=1, run="remote")
    with pytest.raises(lk.FolderLocked, match="elsewhere.invalid"):
        with lk.out_lock(tmp_path):
            pass
    # the same lock with a heartbeat older than STALE_S: stale
    old = time.time() - lk.STALE_S - 5
    os.utime(tmp_path / lk.LOCK_NAME, (old, old))
    with pytest.warns(UserWarning, match="heartbeat"):
        with lk.out_lock(tmp_path):
            pass
    assert lk.read_lock(tmp_path) is None


def test_heartbeat_touches_the_lock(tmp_path, monkeypatch):
    monkeypatch.setattr(lk, "HEARTBEAT_S", 0.05)
    with lk.out_lock(tmp_path):
        p = tmp_path / lk.LOCK_NAME
        old = time.time() - 1000
        os.utime(p, (old, old))
        t0 = time.monotonic()
        while p.stat().st_mtime < old + 500:  # the holder's thread touched it again
            assert time.monotonic() - t0 < HANG_S
            time.sleep(0.02)


def test_one_multi_process_run_is_one_writer(tmp_path):
    rid = lk.run_id("host0:1234", 2)
    assert rid == lk.run_id("host0:1234", 2) != lk.run_id("host0:1235", 2)
    _write_lock(tmp_path, host="elsewhere.invalid", pid=1, run=rid)  # process 0, on another host
    with lk.out_lock(tmp_path, run=rid, process_index=1):  # its process 1: part of the run
        pass
    with lk.out_lock(tmp_path, run=rid):  # another process of the run that got there second
        pass
    with pytest.raises(lk.FolderLocked):
        with lk.out_lock(tmp_path, run=lk.run_id("host0:9999", 2), process_index=1):  # a rival run's process
            pass
    assert json.loads((tmp_path / lk.LOCK_NAME).read_text())["run"] == rid


def test_refused_runs_leave_no_folder_and_foreign_results_are_refused(tmp_path, capsys):
    # issue 24 item 8: the memory refusal comes before the folder exists
    for argv in (["simulate", "--config", "1", "--seeds", "4"],
                 ["reproduce", "--seeds", "4", "--duration", "2", "--no-figures"]):
        out = tmp_path / argv[0] / "sub"
        assert main([*argv, "--out", str(out), "--max-memory", "10"]) == 2
        assert "--max-memory" in capsys.readouterr().err
        assert not out.exists() and not out.parent.exists()
    # a folder holding another command's results is refused, naming them, and left as it was
    t3 = tmp_path / "t3"
    t3.mkdir()
    (t3 / "table3.csv").write_text("x\n")
    assert main(["simulate", "--config", "1", "--seeds", "2", "--out", str(t3), "--force"]) == 2
    err = capsys.readouterr().err
    assert "table3.csv" in err and "jaxfid reproduce" in err, err
    assert sorted(p.name for p in t3.iterdir()) == ["table3.csv"]
    sim = tmp_path / "sim"
    sim.mkdir()
    (sim / "summary.json").write_text("{}")
    assert main(["reproduce", "--seeds", "4", "--duration", "2", "--no-figures", "--out", str(sim)]) == 2
    assert "summary.json" in capsys.readouterr().err


_HOLD = r"""
import sys, time
from pathlib import Path
from jaxfid.studies.lock import out_lock
with out_lock(Path(sys.argv[1]), command="jaxfid sweep"):
    print("held", flush=True)
    sys.stdin.readline()
"""


def test_second_run_on_the_same_out_is_refused(tmp_path):
    # two processes: the first holds the folder's lock (the lock a sweep takes), the
    # second, a real `jaxfid sweep` on the same --out, is refused before any work
    out = tmp_path / "o"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], cwd=ROOT, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        study = tmp_path / "s.toml"
        study.write_text('base = {base = "1", duration = 2.0}\nseeds = 2\n[parameters]\ndel_v = [0.0, 0.05]\n')
        r = subprocess.run([sys.executable, "-m", "jaxfid.cli", "sweep", str(study), "--out", str(out)], cwd=ROOT,
                           capture_output=True, text=True)
        assert r.returncode == 2, r.stderr
        assert "being written by 'jaxfid sweep'" in r.stderr and f"pid {holder.pid}" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
        assert not (out / "chunks").exists()  # refused before any work
    finally:
        holder.stdin.close()
        holder.wait()
    assert lk.read_lock(out) is None  # released by its holder

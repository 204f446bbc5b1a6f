"""Hardening (issue 14) in the store, the study engine and the CLI, each item driven as a
user would (``jaxfid.cli.main``), and the reproduce resume (issue 15 item 5)."""

import csv
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxfid.cli import main
from hang import HANG_S

ROOT = Path(__file__).resolve().parents[1]


def _run(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_item3_estimate_above_the_limit_is_refused_up_front(tmp_path, capsys):
    """Item 3: a job whose memory estimate exceeds the limit (--max-memory, else the
    machine's available memory) is refused before anything runs, naming both figures;
    nothing is written (the estimate's own formula is the reference: 10 MB cannot hold
    Python and JAX's 512 MB)."""
    for argv in (["reproduce", "--seeds", "4", "--duration", "2", "--no-figures"],
                 ["simulate", "--config", "1", "--seeds", "4"]):
        out = tmp_path / argv[0]
        rc, _, err = _run(capsys, *argv, "--out", str(out), "--max-memory", "10")
        assert rc == 2 and "--max-memory" in err and "MB" in err, err
        assert not (out / "chunks").exists() or not any((out / "chunks").iterdir())
        assert not (out / "table3.csv").exists() and not (out / "summary.json").exists()


def test_item4_seed_cap_of_the_independent_ensemble(tmp_path, capsys):
    """Item 4: reproduce refuses first seed + seeds > 10**6 (the independent nominal
    ensemble starts at seed 10**6: the seeds would overlap), naming the cap."""
    rc, _, err = _run(capsys, "reproduce", "--seeds", str(10**6 + 1), "--out", str(tmp_path / "o"))
    assert rc == 2 and "1000000" in err and "independent nominal" in err, err


def test_item6_other_settings_refused_unless_force(tmp_path, capsys):
    """Item 6: reproduce (and simulate) into a folder holding results of other settings is
    refused unless --force; the same settings resume; --force replaces them; figures
    --quick does not write into figures/ by default."""
    out = tmp_path / "t3"
    base = ["reproduce", "--duration", "2", "--no-figures", "--out", str(out)]
    assert _run(capsys, *base, "--seeds", "4")[0] == 0
    first = (out / "table3.csv").read_bytes()
    rc, _, err = _run(capsys, *base, "--seeds", "6")
    assert rc == 2 and "different study" in err and "--force" in err, err
    assert (out / "table3.csv").read_bytes() == first
    assert _run(capsys, *base, "--seeds", "4")[0] == 0  # the same settings: a resume
    assert (out / "table3.csv").read_bytes() == first
    assert _run(capsys, *base, "--seeds", "6", "--force")[0] == 0
    rows = list(csv.DictReader((out / "table3.csv").read_text().splitlines()))
    assert rows[0]["seeds"] == "6"
    sim = tmp_path / "sim"
    c = tmp_path / "c.toml"
    c.write_text('base = "1"\nduration = 2.0\n')
    assert _run(capsys, "simulate", "--config", str(c), "--seeds", "2", "--out", str(sim))[0] == 0
    rc, _, err = _run(capsys, "simulate", "--config", str(c), "--seeds", "3", "--out", str(sim))
    assert rc == 2 and "other settings" in err and "seeds" in err, err
    assert _run(capsys, "simulate", "--config", str(c), "--seeds", "3", "--out", str(sim), "--force")[0] == 0
    assert len(json.loads((sim / "summary.json").read_text())["seeds"]) == 3
    p = main.__globals__["build_parser"]().parse_args(["figures", "--quick"])
    assert p.out is None  # resolved to results/figures_quick in cmd_figures, never figures/


def test_item7_out_is_checked_before_any_work(tmp_path, capsys):
    """Item 7: --out naming an existing file or a read-only folder is refused before any
    work, one line naming the path (no traceback), for every command that writes."""
    f = tmp_path / "afile"
    f.write_text("x")
    cases = [["reproduce", "--seeds", "4", "--duration", "2", "--no-figures"], ["simulate", "--config", "1"],
             ["remnant", "--plant", "1/(0)", "--dvar", "1"], ["figures", "--quick"]]
    for argv in cases:
        rc, _, err = _run(capsys, *argv, "--out", str(f))
        assert rc == 2 and str(f) in err and "existing file" in err and "Traceback" not in err, (argv, err)
    if os.geteuid() != 0:  # root writes anywhere: the read-only case needs a user
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        rc, _, err = _run(capsys, "simulate", "--config", "1", "--out", str(ro / "sub"))
        assert rc == 2 and "cannot create" in err


def test_item8_truncated_chunk_is_recomputed_and_interrupt_is_clean(tmp_path, capsys):
    """Item 8: a truncated chunk file in reproduce's folder is recomputed (sweep's
    behaviour), giving the same table; Ctrl-C (SIGINT) prints one line, no traceback."""
    out = tmp_path / "t3"
    argv = ["reproduce", "--seeds", "4", "--duration", "2", "--no-figures", "--chunk", "2", "--out", str(out)]
    assert _run(capsys, *argv)[0] == 0
    first = (out / "table3.csv").read_bytes()
    chunk = sorted((out / "chunks").glob("*-s*.npz"))[0]
    chunk.write_bytes(chunk.read_bytes()[:100])
    assert _run(capsys, *argv)[0] == 0
    assert (out / "table3.csv").read_bytes() == first
    out2 = tmp_path / "t3b"
    proc = subprocess.Popen([sys.executable, "-m", "jaxfid.cli", "reproduce", "--seeds", "64", "--no-figures",
                             "--out", str(out2)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not (out2 / "study.toml").exists():
        assert proc.poll() is None and time.monotonic() - t0 < HANG_S
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=HANG_S)[1].decode()
    assert proc.returncode in (130, 0), err
    assert "Traceback" not in err, err[-2000:]
    if proc.returncode == 130:
        assert "interrupted; finished chunks are kept" in err


def test_item9_cli_numbers_are_checked(tmp_path, capsys):
    """Item 9 (CLI part): --chunk -3 and --devices 0 are refused naming the option and the
    allowed range; the memory estimate is never printed negative."""
    rc, out, err = _run(capsys, "reproduce", "--chunk", "-3", "--out", str(tmp_path / "a"))
    assert rc == 2 and "chunk" in err and ">= 1" in err and "-" not in out.split("memory estimate")[-1][:10]
    with pytest.raises(SystemExit):  # argparse: "argument --devices: must be >= 1, got 0"
        main(["reproduce", "--out", str(tmp_path / "b"), "--devices", "0"])
    assert "--devices: must be >= 1, got 0" in capsys.readouterr().err
    main.__globals__["build_parser"]().parse_args(["sweep", "x", "--out", "y", "--devices", "64"])
    assert "more than this machine's" in capsys.readouterr().err
    from jaxfid.runtime import configure

    with pytest.raises(ValueError, match="devices must be an integer >= 1"):
        configure(devices=0)


def test_item10_simulate_reports_every_metric_and_base_accepts_a_file(tmp_path, capsys):
    """Item 10: `jaxfid simulate` reports every metric column of table3.csv against the
    nominal a study would use -- equal to Table 3's row for the same configuration and
    seeds (the reference: reproduce, run here) -- and a study's base may name a file."""
    t3 = tmp_path / "t3"
    assert _run(capsys, "reproduce", "--seeds", "4", "--duration", "2", "--no-figures", "--out", str(t3))[0] == 0
    row = next(r for r in csv.DictReader((t3 / "table3.csv").read_text().splitlines()) if r["config"] == "2")
    c = tmp_path / "two.toml"
    c.write_text('base = "2"\nduration = 2.0\n')
    assert _run(capsys, "simulate", "--config", str(c), "--seeds", "4", "--out", str(tmp_path / "s"))[0] == 0
    m = json.loads((tmp_path / "s" / "summary.json").read_text())["metrics"]
    for k in ("metric", "metric_roll", "metric_heave", "metric_mean", "noise_floor", "noise_floor_mean"):
        assert f"{m[k]:.6g}" == row[k], k
    from jaxfid.studies.study import resolve_study

    s = resolve_study({"base": str(c), "seeds": 2, "parameters": {"del_v": [0.05]}})
    assert s.base.motion == "small" and s.base.duration == 2.0


def test_item12_plot_cuts_and_refusals(tmp_path, capsys):
    """Item 12: on a two-parameter study, --fix of one parameter draws a 1-D cut (a line),
    a value that was never swept and a repeated axis are refused by name."""
    study = tmp_path / "s.toml"
    study.write_text('base = {base = "1", duration = 2.0}\nseeds = 2\n[parameters]\ndel_v = [0.0, 0.05]\n'
                     'motion_gain_roll = [0.4, 0.6]\n')
    out = tmp_path / "o"
    assert _run(capsys, "sweep", str(study), "--out", str(out))[0] == 0
    rc, text, _ = _run(capsys, "plot", str(out), "--x", "del_v", "--fix", "motion_gain_roll=0.6")
    assert rc == 0 and "line.png" in text
    rc, _, err = _run(capsys, "plot", str(out), "--x", "del_v", "--fix", "motion_gain_roll=0.5")
    assert rc == 2 and "not a value of the study" in err
    rc, _, err = _run(capsys, "plot", str(out), "--x", "del_v", "--y", "del_v")
    assert rc == 2 and "both 'del_v'" in err
    rc, text, _ = _run(capsys, "plot", str(out), "--out", str(tmp_path))
    assert rc == 0 and (tmp_path / "map.png").is_file()


def test_item13_files_are_0644_and_version(tmp_path, capsys):
    """Item 13 (part): every file the store writes is mode 0644 (results.csv/npz had 0600
    before); `jaxfid --version` prints the version."""
    out = tmp_path / "t3"
    assert _run(capsys, "reproduce", "--seeds", "4", "--duration", "2", "--no-figures", "--out", str(out))[0] == 0
    files = [p for p in out.rglob("*") if p.is_file()]
    assert len(files) >= 8
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p
    with pytest.raises(SystemExit):
        main(["--version"])
    assert "jaxfid" in capsys.readouterr().out


_KILL_CHILD = """
import sys, time
import jaxfid.studies.store as store
orig = store.os.replace
def slow_replace(src, dst, _orig=orig):
    time.sleep(0.3)
    return _orig(src, dst)
store.os.replace = slow_replace
from jaxfid.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_reproduce_killed_resumes_to_identical_csv(tmp_path, capsys):
    """Issue 15 item 5: reproduce killed (SIGKILL) with a chunk in flight (a pause before
    the rename injected from the test side) and rerun gives a table3.csv and results.csv
    byte-identical to an uninterrupted run's."""
    argv = ["reproduce", "--seeds", "8", "--duration", "2", "--no-figures", "--chunk", "2", "--devices", "1"]
    ref = tmp_path / "ref"
    assert _run(capsys, *argv, "--out", str(ref))[0] == 0
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, *argv, "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not any((out / "chunks").glob("*-s*.npz")) if (out / "chunks").is_dir() else True:
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.monotonic() - t0 < HANG_S
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list((out / "chunks").glob("*-s*.npz")))
    assert 1 <= done < 4 and not (out / "table3.csv").exists()
    assert _run(capsys, *argv, "--out", str(out))[0] == 0
    for f in ("table3.csv", "results.csv"):
        assert (out / f).read_bytes() == (ref / f).read_bytes(), f


def test_sweep_on_two_devices_equals_one(tmp_path):
    """Issue 15 item 5: a study run with --devices 2 (seeds sharded over two host devices)
    gives a results.csv byte-identical to --devices 1 (fresh interpreters)."""
    study = tmp_path / "s.toml"
    study.write_text('base = {base = "1", duration = 3.0}\nseeds = 12\n[parameters]\ndel_v = [0.0, 0.05]\n')
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    for n in (1, 2):
        p = subprocess.run([sys.executable, "-m", "jaxfid.cli", "sweep", str(study), "--out", str(tmp_path / f"d{n}"),
                            "--devices", str(n)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=HANG_S)
        assert p.returncode == 0, p.stderr[-2000:]
    assert (tmp_path / "d1" / "results.csv").read_bytes() == (tmp_path / "d2" / "results.csv").read_bytes()
    assert np.array_equal(np.load(tmp_path / "d1" / "results.npz")["hqsf"], np.load(tmp_path / "d2" / "results.npz")["hqsf"],
                          equal_nan=True)

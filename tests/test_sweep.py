"""Studies (issues 7, 12): study validation with key paths, resumable chunked runs
(SIGKILL part way, rerun, identical results.csv), changed-study refusal, headless maps."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxfid.plots.sweep import plot_study
from jaxfid.studies.study import load_study, mirror_comparison, read_results, resolve_study, study_toml
from jaxfid.studies.study import run_study as run_sweep
from hang import HANG_S

ROOT = Path(__file__).resolve().parents[1]

# 2 x 2 delays, 4 s runs, 4 seeds: 4 points + 2 nominal ensembles = 6 runs, in blocks of 2
# configurations x 2 seeds = 6 chunks
TINY = """\
name = "tiny"
base = {base = "1", duration = 4.0}
seeds = 4
[parameters]
del_m = [0.0, 0.05]
del_v = {start = 0.0, stop = 0.05, step = 0.05}
[run]
configs_per_chunk = 2
seeds_per_chunk = 2
"""


def _write(tmp_path, text, name="study.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One uninterrupted run of TINY (shared by several tests)."""
    d = tmp_path_factory.mktemp("tiny")
    study = _write(d, TINY)
    res = run_sweep(study, d / "out")
    return study, d / "out", res


#: the child process of the kill tests: the sweep CLI, with (optionally) a pause injected
#: from the test side between writing a chunk's temporary file and renaming it (the store
#: has no hook of its own: nothing in production code waits for a test)
_CHILD = """
import sys, time
import jaxfid.studies.store as store
delay = float(sys.argv[1])
if delay:
    orig = store.os.replace
    def slow_replace(src, dst, _orig=orig):
        time.sleep(delay)
        return _orig(src, dst)
    store.os.replace = slow_replace
from jaxfid.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _kill_after_first_chunk(study, out, *, delay: float, extra: float = 0.0):
    """Start the sweep in a child, SIGKILL it once a chunk is on disk (``extra`` seconds
    later); return the chunks finished before the kill."""
    cmd = [sys.executable, "-c", _CHILD, str(delay), "sweep", str(study), "--out", str(out), "--devices", "1"]
    proc = subprocess.Popen(cmd, env=dict(os.environ, MPLBACKEND="Agg"), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    t0 = time.monotonic()
    chunks = out / "chunks"
    while not (chunks.is_dir() and any(chunks.glob("g*-s*.npz"))):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() - t0 < HANG_S, "no chunk written: the child hung"
        time.sleep(0.01)
    time.sleep(extra)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return {p.name for p in chunks.glob("g*-s*.npz")}, proc.returncode


def test_killed_sweep_resumes_to_identical_results(tiny_run, tmp_path):
    """A sweep killed (SIGKILL) while a chunk is in flight (a 0.3 s pause injected from
    the test side before the rename) and then rerun gives a results.csv byte-identical to
    an uninterrupted run's, reuses the finished chunks and leaves no temporary file."""
    study, ref_dir, _ = tiny_run
    out = tmp_path / "out"
    done_before, rc = _kill_after_first_chunk(study, out, delay=0.3)
    assert rc == -signal.SIGKILL
    assert 1 <= len(done_before) < 6, done_before
    assert not (out / "results.csv").exists()
    res = run_sweep(study, out)
    computed, skipped = res["chunks"]
    assert skipped == len(done_before) and computed + skipped == 6
    assert not list((out / "chunks").glob(".*.part")), "the killed chunk's temporary file was left behind"
    assert (out / "results.csv").read_bytes() == (ref_dir / "results.csv").read_bytes()


def test_killed_at_random_points_resumes_to_identical_results(tiny_run, tmp_path):
    """Without any injected pause, kills at three random moments after the first chunk
    (seeded: reproducible) each resume to the uninterrupted run's results.csv, byte for
    byte (a kill may land in a write, a rename, the outputs or after the end)."""
    study, ref_dir, _ = tiny_run
    rng = np.random.default_rng(12)
    for k, extra in enumerate(rng.uniform(0.0, 1.5, 3)):
        out = tmp_path / f"out{k}"
        _kill_after_first_chunk(study, out, delay=0.0, extra=float(extra))
        res = run_sweep(study, out)
        assert sum(res["chunks"]) == 6
        assert not list((out / "chunks").glob(".*.part"))
        assert (out / "results.csv").read_bytes() == (ref_dir / "results.csv").read_bytes(), extra


def test_results_files(tiny_run):
    """results.csv: swept parameters then the table3 columns; results.npz: one ensemble
    HQSF per grid point (NaN where unstable); study.toml resolves to the same study."""
    study_path, out, res = tiny_run
    text = (out / "results.csv").read_text().splitlines()
    head = text[0].split(",")
    assert head[:3] == ["point", "del_m", "del_v"]
    assert head[3:15] == ["status", "metric", "metric_roll", "metric_heave", "metric_mean", "metric_ci_low",
                          "metric_ci_high", "noise_floor", "noise_floor_mean", "unstable_fraction", "linear_stable",
                          "seeds"]
    assert len(text) == 5
    z = np.load(out / "results.npz")
    assert z["hqsf"].shape == (4, 2, z["omega"].size)
    assert list(z["param_del_v"]) == [0.0, 0.05, 0.0, 0.05]
    stable = z["stable"]
    assert np.isfinite(z["hqsf"][stable]).all() and np.isnan(z["hqsf"][~stable]).all()
    assert np.isfinite(z["metric"][stable]).all()
    again = resolve_study(load_study(out / "study.toml"))
    assert again.hash == res["study"].hash
    assert study_toml(again) == (out / "study.toml").read_text()
    v = (out / "versions.json").read_text()
    assert '"jax"' in v and res["study"].hash in v


def test_rerun_skips_and_changed_study_refused(tiny_run, tmp_path):
    """Rerunning the same study computes nothing; a changed study in the same directory is
    refused (nothing mixed, nothing written); a label change is not a change."""
    study, out, _ = tiny_run
    before = (out / "results.csv").read_bytes()
    res = run_sweep(study, out)
    assert res["chunks"] == (0, 6)
    assert (out / "results.csv").read_bytes() == before
    changed = _write(tmp_path, TINY.replace("seeds = 4", "seeds = 6"))
    with pytest.raises(ValueError, match="different study"):
        run_sweep(changed, out)
    changed = _write(tmp_path, TINY.replace("del_m = [0.0, 0.05]", "del_m = [0.0, 0.025]"))
    with pytest.raises(ValueError, match="different study"):
        run_sweep(changed, out)
    relabel = _write(tmp_path, TINY.replace('name = "tiny"', 'name = "renamed"\ndescription = "x"'))
    assert run_sweep(relabel, out)["chunks"] == (0, 6)
    assert (out / "results.csv").read_bytes() == before


@pytest.mark.parametrize("edit, path", [
    (("[run]", "colour = 3\n[run]"), "colour"),
    (("[parameters]", "[parameters]\ndel_x = [0.0]"), "parameters.del_x"),
    (("seeds = 4", "seeds = {count = 4, begin = 1}"), "seeds.begin"),
    (("configs_per_chunk = 2", "configs_per_chunk = 2\nthreads = 2"), "run.threads"),
    (('base = {base = "1", duration = 4.0}', 'base = {base = "1", durat = 4.0}'), "base.durat"),
    (("del_v = {start = 0.0, stop = 0.05, step = 0.05}", "del_v = {start = 0.0, stop = 0.05, stp = 0.05}"),
     "parameters.del_v.stp"),
])
def test_unknown_keys_refused(tmp_path, edit, path):
    with pytest.raises(ValueError, match=f"{path}: unknown"):
        run_sweep(_write(tmp_path, TINY.replace(*edit)), tmp_path / "out")
    assert not (tmp_path / "out").exists()  # refused before anything ran


@pytest.mark.parametrize("edit, path, why", [
    (("del_m = [0.0, 0.05]", "del_m = [0.0, -0.05]"), r"parameters\.del_m\[1\]", "delay >= 0"),
    (("del_v = {start = 0.0, stop = 0.05, step = 0.05}", "del_v = {start = -0.05, stop = 0.05, step = 0.05}"),
     r"parameters\.del_v\[0\]", "delay >= 0"),
    (("del_m = [0.0, 0.05]", "del_m = []"), r"parameters\.del_m", "empty value list"),
    (("del_m = [0.0, 0.05]", "del_m = [0.0, 0.0525]"), r"parameters\.del_m\[1\]", "whole number of steps"),
    (("del_m = [0.0, 0.05]", 'del_m = [0.0, "a"]'), r"parameters\.del_m\[1\]", "expected a number"),
    (("del_m = [0.0, 0.05]", "del_m = [0.0, 0.05]\ndvar_rate = [-0.1]"), r"parameters\.dvar_rate\[0\]", ">= 0"),
    (("del_m = [0.0, 0.05]", 'del_m = [0.0, 0.05]\nmotion = ["huge"]'), r"parameters\.motion\[0\]", "motion kind"),
    (("del_m = [0.0, 0.05]", "del_m = [0.0, 0.05]\nmotion_break_roll = [0.0]"), r"parameters\.motion_break_roll\[0\]",
     "> 0"),
    (("seeds = 4", "seeds = 1"), "seeds", ">= 2"),
    (("seeds = 4", "seeds = 2.5"), "seeds", "integer"),
    (("seeds = 4", 'seeds = 4\ngrid = "diagonal"'), "grid", "full"),
    ((("seeds = 4", 'seeds = 4\ngrid = "zip"'), ("del_m = [0.0, 0.05]", "del_m = [0.0, 0.05, 0.1]")),
     r"parameters\.del_v", "equal length"),
    (("seeds = 4", 'seeds = 4\n[outputs]\nband = [0.01, 10.0]'), r"outputs\.band", "metric's frequency grid"),
    (("seeds = 4", 'seeds = 4\n[outputs]\nkeep = ["everything"]'), r"outputs\.keep\[0\]", "unknown output"),
    (('base = {base = "1", duration = 4.0}', "base = 14"), "base", "unknown Table 3"),
])
def test_bad_values_refused(tmp_path, edit, path, why):
    text = TINY
    for a, b in (edit if isinstance(edit[0], tuple) else [edit]):
        assert a in text
        text = text.replace(a, b)
    with pytest.raises(ValueError, match=f"{path}.*{why}"):
        run_sweep(_write(tmp_path, text), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_refusal_names_the_key(tmp_path, capsys):
    from jaxfid.cli import main

    p = _write(tmp_path, TINY.replace("del_m = [0.0, 0.05]", "del_m = [0.0, -0.015]"))
    assert main(["sweep", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "parameters.del_m[1]" in err and "-0.015" in err


def test_ranges_lists_and_motion_filter_parameters():
    """Inclusive float-safe ranges; full grid (last parameter fastest) and zip; motion-filter
    gain / break frequency build the Table 1 shorthand; the nominal keeps the paper's
    simulator and takes the point's run settings."""
    raw = {"base": "1", "seeds": 2, "parameters": {"del_m": {"start": 0.0, "stop": 0.15, "step": 0.015},
                                                     "del_v": [0.0, 0.03]}}
    st = resolve_study(raw)
    vals = dict(st.parameters)["del_m"]
    assert len(vals) == 11 and vals[3] == 0.045 and vals[-1] == 0.15
    assert len(st.configs) == 22 and st.points[1] == (0.0, 0.03) and st.points[2] == (0.015, 0.0)
    z = resolve_study({"base": "1", "seeds": 2, "grid": "zip",
                       "parameters": {"del_m": [0.0, 0.05], "del_v": [0.05, 0.0]}})
    assert z.points == ((0.0, 0.05), (0.05, 0.0))
    m = resolve_study({"base": "1", "seeds": 2, "parameters": {"motion_gain_roll": [0.4, 0.8],
                                                                 "motion_break_vertical": [0.6]}})
    mo = dict(m.configs[1].motion_overrides)
    assert mo["roll"] == "0.8(0)^2/[0.707,0.5]" and mo["vertical"] == "0.8(0)^2/[0.707,0.6]"
    with pytest.raises(ValueError, match="parameters.motion_gain_roll.*no gain"):
        resolve_study({"base": "nominal", "seeds": 2, "parameters": {"motion_gain_roll": [0.4]}})
    from jaxfid.studies.study import _nominal_for, _plan

    d = resolve_study({"base": {"base": "1", "duration": 4.0}, "seeds": 2, "parameters": {"ts": [0.06, 0.03]}})
    plan = _plan(d)
    nom = plan.runs[plan.point_nominal[1][0]].cfg
    assert nom.ts == 0.06 and nom.motion == "perfect" and nom.duration == 4.0
    assert len(plan.groups) == 2  # ts 0.03 has its own layout
    assert _nominal_for(d.configs[0]) == _nominal_for(d.configs[1])


def test_plot_map_and_line_headless(tiny_run, tmp_path):
    """`jaxfid plot DIR` draws a map for two swept parameters and a line for one (Agg)."""
    from jaxfid.cli import main

    _, out, _ = tiny_run
    assert os.environ.get("MPLBACKEND") == "Agg"
    png = tmp_path / "map.png"
    assert main(["plot", str(out), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000
    one = _write(tmp_path, TINY.replace("del_m = [0.0, 0.05]\n", "").replace("base = {", 'base = {dvar = 0.1, '),
                 "one.toml")
    run_sweep(one, tmp_path / "one")
    p = plot_study(tmp_path / "one", metric="metric_mean")
    assert p.name == "line.png" and p.stat().st_size > 10000
    _, rows = read_results(out)
    mc = mirror_comparison(rows)
    assert mc["pairs"] == 1


def test_outputs_with_complex64_dfts_match(tiny_run, tmp_path, monkeypatch):
    """Large studies gather their DFTs as complex64 (engine.DFT_STORE_BUDGET_BYTES): the
    same finished chunks summarised that way give every metric of the complex128 summary
    to 1e-5 relative (reference: the uninterrupted complex128 run of the fixture)."""
    import shutil

    from jaxfid.studies import engine

    study, ref_dir, _ = tiny_run
    out = tmp_path / "out"
    shutil.copytree(ref_dir, out)
    monkeypatch.setattr(engine, "DFT_STORE_BUDGET_BYTES", 0)
    res = run_sweep(study, out)
    assert res["chunks"] == (0, 6)  # nothing recomputed: only the outputs
    a, b = np.load(ref_dir / "results.npz"), np.load(out / "results.npz")
    for k in ("metric", "metric_mean", "metric_ci_low", "metric_ci_high", "hqsf"):
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, equal_nan=True, err_msg=k)
    assert np.array_equal(a["stable"], b["stable"])


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_give_the_same_results(tiny_run, tmp_path):
    """The same study run as two local CPU processes (jax.distributed on a free loopback
    port, each on its own device, disjoint shares of the chunks into one folder, process 0
    writing) gives a results.csv byte-identical to one process's (the fixture's run)."""
    study, ref_dir, _ = tiny_run
    out = tmp_path / "out"
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_", "JAXFID_"))}
    env["MPLBACKEND"] = "Agg"
    cmd = lambda i: [sys.executable, "-m", "jaxfid.cli", "sweep", str(study), "--out", str(out), "--devices", "1",
                     "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)]
    procs = [subprocess.Popen(cmd(i), env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for i in range(2)]
    outs = [p.communicate(timeout=HANG_S) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e.decode()[-3000:]
    log1 = outs[1][1].decode()
    assert "process 1 of 2: 3 chunks" in log1, log1[-2000:]
    assert (out / "results.csv").read_bytes() == (ref_dir / "results.csv").read_bytes()

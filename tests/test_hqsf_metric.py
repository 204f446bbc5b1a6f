"""Empirical HQSF estimator, fidelity metric and the Table 3 job (SPEC 8; issue 4)."""

import csv

import numpy as np
import pytest
import scipy.signal

from jaxfid.config import table3_config
from jaxfid.discrete import config_pilot
from jaxfid.estimate.hqsf import analytic_hqsf, ensemble_hqsf, per_record_hqsf
from jaxfid.model.loop import build_network
from jaxfid.estimate.metric import axis_metric, bootstrap_ci, fidelity_metric
from jaxfid.studies.engine import simulate


@pytest.fixture(scope="module")
def records_run():
    cfg = table3_config("1", duration=20.0)
    return cfg, simulate([cfg], np.arange(3), records=True)


def test_streamed_dft_equals_direct_dft(records_run):
    """The single-frequency DFTs accumulated inside the scan equal a direct DFT of the
    records, sum_k x[k] exp(-j w t_k) dt, computed with numpy."""
    cfg, r = records_run
    t = r.records["time"]
    E = np.exp(-1j * np.outer(t, r.omega)) * cfg.dt
    for j, (c, u) in enumerate((("phi_c", "u_m_roll"), ("hdot_c", "u_m_heave"))):
        Cd = r.records[c][0] @ E
        Ud = r.records[u][0] @ E
        np.testing.assert_allclose(r.C[0, :, j], Cd, rtol=1e-9, atol=1e-9 * np.abs(Cd).max())
        np.testing.assert_allclose(r.U[0, :, j], Ud, rtol=1e-9, atol=1e-9 * np.abs(Ud).max())


def test_h1_matches_scipy_csd_on_fft_grid():
    """On FFT-bin frequencies (where the grids meet), the ensemble H1 estimate
    |sum conj(C) U| / sum |C|^2 equals |P_cu| / P_cc from scipy.signal.csd / welch with
    one boxcar segment per record, averaged over records."""
    cfg = table3_config("1", duration=20.0)
    n = cfg.steps
    k = np.arange(3, 120, 7)
    om = 2 * np.pi * k / (n * cfg.dt)
    r = simulate([cfg], np.arange(4), records=True, omega=om)
    H1 = ensemble_hqsf(r.C[0, :, 0], r.U[0, :, 0], axis=0)
    c = r.records["phi_c"][0]
    u = r.records["u_m_roll"][0]
    kw = dict(fs=1 / cfg.dt, window="boxcar", nperseg=n, detrend=False, axis=-1)
    f, Pcu = scipy.signal.csd(c, u, **kw)
    _, Pcc = scipy.signal.welch(c, **kw)
    ref = np.abs(Pcu.mean(axis=0)) / Pcc.mean(axis=0)
    np.testing.assert_allclose(H1, ref[k], rtol=1e-8)


def test_cues_off_empirical_hqsf_converges_to_analytic():
    """Cues off (c deterministic): the streamed DFTs obey the analytic loop with exact
    delays, U = H_cc C + H_cross C_other (both outer loops cut), with an error that halves
    with dt (first order, ZOH); and the plain ratio |U/C| is within 3% of the analytic
    HQSF on 0.1-3 rad/s (the rest is the small cross-axis term)."""
    errs = []
    for dt in (0.01, 0.005, 0.0025):
        cfg = table3_config("1", cues=False, dt=dt, duration=30.0)
        r = simulate([cfg], [0])
        net = build_network(config_pilot(cfg), "large", del_m=cfg.del_m, del_v=cfg.del_v)
        core = net.cut("phi_c", "hdot_c").core(delays="port", cues="off")
        H = core.freqresp(r.omega, externals=["phi_c", "hdot_c"])
        Hm = H[:, [core.index("u_m_roll"), core.index("u_m_heave")], :]  # (w, axis, cmd)
        band = (r.omega >= 0.1) & (r.omega <= 3.0)
        C, U = r.C[0, 0], r.U[0, 0]  # (2, w)
        pred = np.einsum("wac,cw->aw", Hm, C)
        errs.append(np.max(np.abs(U - pred)[:, band] / np.abs(U)[:, band].max(axis=1, keepdims=True)))
        if dt == 0.0025:
            for j, ax in enumerate(("roll", "heave")):
                ratio = per_record_hqsf(C[j], U[j])[band] / analytic_hqsf(net, ax, r.omega)[band]
                assert np.median(np.abs(ratio - 1)) < 0.03
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 1.6) & (ratios < 2.6)), (errs, ratios)
    assert errs[-1] < 0.02


def test_metric_is_a_normalised_area():
    """Eq. 9 on analytic shapes: |H_sim - H_nom| = 0.1 H_nom gives 0.1 exactly; identical
    HQSFs give 0; the metric is symmetric in a shift of sign of the difference."""
    om = np.linspace(0.1, 10, 199)
    Hn = np.stack([1 + om, 2 / (1 + om)])
    assert np.allclose(fidelity_metric(1.1 * Hn, Hn, om), 0.1)
    assert np.allclose(fidelity_metric(0.9 * Hn, Hn, om), 0.1)
    assert fidelity_metric(Hn, Hn, om) == 0
    # hand trapezoid for one axis
    d = np.abs(1.3 * Hn[0] - Hn[0])
    ref = np.sum((d[1:] + d[:-1]) / 2 * np.diff(om)) / np.sum((Hn[0][1:] + Hn[0][:-1]) / 2 * np.diff(om))
    assert abs(axis_metric(1.3 * Hn[0], Hn[0], om) - ref) < 1e-12
    with pytest.raises(ValueError, match="band"):
        fidelity_metric(Hn, Hn, om, band=(0.01, 10))


def test_bootstrap_interval_covers_mean():
    """Bootstrap 95% interval of the mean of a normal sample is close to mean +- 1.96 s/sqrt(n)."""
    x = np.random.default_rng(1).normal(3.0, 2.0, size=400)
    lo, hi = bootstrap_ci(x)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    assert abs((hi - lo) / 2 - half) / half < 0.15
    assert lo < x.mean() < hi


def test_reproduce_twice_identical_csv(tmp_path):
    """`run_table3` twice with the same seeds (fresh output folders) writes byte-identical
    table3.csv files; the header is the issue's column list; unstable rows have empty
    metric cells and no NaN appears anywhere."""
    from jaxfid.studies.table3 import COLUMNS, run_table3, write_table3

    outs = []
    for k in range(2):
        res = run_table3(4, overrides={"duration": 8.0}, cache_dir=tmp_path / f"c{k}")
        write_table3(res, tmp_path / f"o{k}")
        outs.append((tmp_path / f"o{k}" / "table3.csv").read_text())
    assert outs[0] == outs[1]
    rows = list(csv.DictReader(outs[0].splitlines()))
    assert list(rows[0].keys()) == COLUMNS
    assert [r["config"] for r in rows] == ["nominal"] + [str(i) for i in range(1, 14)]
    assert "nan" not in outs[0].lower()
    for r in rows:
        assert r["status"] in ("stable", "unstable") and r["paper_status"] in ("stable", "unstable")
        assert r["linear_stable"] in ("true", "false")
        if r["status"] == "unstable":
            assert r["metric"] == "" and r["metric_mean"] == ""
    assert {r["config"] for r in rows if r["status"] == "unstable"} >= {"11"}


def test_reproduce_resumes_from_chunks(tmp_path):
    """A rerun in the same folder loads every finished chunk instead of recomputing and
    gives the same table."""
    from jaxfid.studies.table3 import run_table3

    a = run_table3(4, overrides={"duration": 4.0}, cache_dir=tmp_path, chunk=2)
    b = run_table3(4, overrides={"duration": 4.0}, cache_dir=tmp_path, chunk=2)
    assert b["timing"]["chunks_cached"] == 2
    assert [r["metric"] for r in a["rows"]] == [r["metric"] for r in b["rows"]]


def test_reproduce_cli_duration_and_memory_note(tmp_path, capsys):
    """`jaxfid reproduce --duration S` runs every configuration for S seconds (recorded in
    table3.json), prints the memory estimate before it starts, and a bad duration is
    refused naming the parameter."""
    import json

    from jaxfid.cli import main

    out = tmp_path / "t3"
    assert main(["reproduce", "--seeds", "4", "--duration", "2", "--no-figures", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.index("memory estimate") < text.index("wall time")
    doc = json.loads((out / "table3.json").read_text())
    assert {c["duration"] for c in doc["settings"]["configs"].values()} == {2.0}
    assert main(["reproduce", "--seeds", "4", "--duration", "-1", "--out", str(tmp_path / "bad")]) != 0
    assert "duration" in capsys.readouterr().err

"""Tests of the dvar calibration and reference spectra (jaxfid.studies.calibrate; SPEC 10).

The calibration's loss and gradient run through the study kernel
(:class:`jaxfid.studies.calibrate.RemnantProblem`: the remnant task rebuilt by the
parametric build, run by ``jaxfid.kernel.rollout``).  Each test names its independent
reference in its docstring: central finite differences of the same loss, and the remnant
scan of :class:`jaxfid.studies.remnant.RemnantModel` (its own reduced discretisation of the
same loop and its own K_e/K_1 solve, tested against python-control in tests/test_remnant.py),
kept as the reference the kernel path is checked against.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest


from jaxfid.studies import calibrate as C
from jaxfid import cli
from jaxfid.studies import remnant as R

TINY = dict(nperseg=1024, segments=3, settle=2.0)  # 10.24 s analysed per seed, 1.23 rad/s bins
TINY_CLI = ["--nperseg", "1024", "--segments", "3"]


@pytest.fixture(scope="module")
def tiny():
    """1/s remnant task on the kernel, short record, and a flat -20 dB reference on a log grid."""
    return C.RemnantProblem("1/(0)", **TINY), C.resolve_reference("levison1969_flat")


#: the gradient point and seeds of the gradient tests (one compile of each function)
THETA = (math.log(0.7), math.log(10.0))
GSEEDS = np.arange(10**6, 10**6 + 2)
GBAND = (1.5, 40)


def _ref_args(ref, band):
    sel = (ref.omega >= band[0]) & (ref.omega <= band[1])
    return jnp.asarray(np.log(ref.omega[sel])), jnp.asarray(ref.psd_db[sel])


def _scan_loss(plant, ref, band, seeds):
    """The calibration loss through the remnant scan (RemnantModel): the reference."""
    m = R.build(plant=plant, **TINY)
    psd = R._psd_db_fn(*m.statics, m.task.n_skip, int(m.task.nperseg))
    rw, rd = _ref_args(ref, band)
    keys, mats, c = m.keys(seeds), tuple(m.mats), jnp.asarray(m.command)

    def loss(theta):
        omega, db, ok = psd(mats, c, jnp.exp(theta[0]), jnp.exp(theta[1]), keys)
        return jnp.mean((jnp.interp(rw, jnp.log(omega[1:]), db[1:]) - rd) ** 2)

    return jax.jit(jax.value_and_grad(loss))


# -- reference files ------------------------------------------------------------------------
def test_shipped_references_match_their_formulas():
    """The shipped CSVs equal the stated formulas: flat 10 log10(0.01) = -20 dB and
    10 log10(K^2/(1+T^2 w^2)) with K^2 = 0.02, T = 0.2 s (independent reference: the
    formulas written out here), with provenance and convention in the header."""
    lev = C.resolve_reference("levison1969_flat")
    assert np.allclose(lev.psd_db, -20.0)
    fo = C.resolve_reference("first_order")
    assert np.allclose(fo.psd_db, 10 * np.log10(0.02 / (1 + (0.2 * fo.omega) ** 2)), atol=1e-6)
    for ref in (lev, fo):
        head = "\n".join(ref.header)
        for word in ("STAND-IN", "Jex", "AMRL-TR-71-63", "one-sided", "per rad/s", "mean-square displayed error"):
            assert word in head
        assert ref.omega[0] <= 0.3 and ref.omega[-1] >= 10
    assert "Levison" in "\n".join(lev.header)
    assert "K^2/(1 + T^2 omega^2)" in "\n".join(fo.header)


def test_reader_converts_sidedness_and_units(tmp_path):
    """A two-sided per-Hz curve is converted to one-sided per rad/s: +10 log10(2) and
    -10 log10(2 pi) dB (independent reference: the definitions of the two conventions)."""
    p = tmp_path / "user.csv"
    p.write_text("# my digitised curve\n# sidedness: two-sided\n# units: per Hz\npsd_db,omega_rad_s\n-10,1\n-12,2\n-14,4\n")
    ref = C.read_reference(p)
    assert np.allclose(ref.omega, [1, 2, 4])
    assert np.allclose(ref.psd_db, np.array([-10, -12, -14]) + 10 * np.log10(2) - 10 * np.log10(2 * np.pi))


@pytest.mark.parametrize("text, match", [
    ("# x\nomega_rad_s,power\n1,2\n2,3\n", "missing column"),
    ("# x\nomega_rad_s,psd_db\n1,-20\n1,-20\n2,-20\n", "strictly increasing"),
    ("# x\nomega_rad_s,psd_db\n2,-20\n1,-20\n", "strictly increasing"),
    ("# x\nomega_rad_s,psd_db\n1,-20\n2,abc\n", "not two numbers"),
    ("# x\n", "no column header"),
])
def test_reader_bad_files_name_the_file(tmp_path, text, match):
    """Bad reference CSVs raise ValueError naming the file (independent: the issue's
    "Bad input" list)."""
    p = tmp_path / "bad_ref.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=match) as exc:
        C.read_reference(p)
    assert "bad_ref.csv" in str(exc.value)


def test_band_outside_reference_range_names_file(tiny, tmp_path):
    """A band outside the reference's frequency range is refused, naming the file."""
    m, _ = tiny
    p = tmp_path / "narrow.csv"
    p.write_text("omega_rad_s,psd_db\n2,-20\n5,-20\n8,-20\n")
    ref = C.read_reference(p)
    with pytest.raises(ValueError, match="narrow.csv"):
        C.calibrate(m, ref, band=(1.5, 8), iterations=0, seeds=1)
    with pytest.raises(ValueError, match="band"):
        C.calibrate(m, ref, band=(5, 3), iterations=0, seeds=1)


def test_unknown_reference_and_overlapping_seeds(tiny, tmp_path):
    """An unknown reference name is refused; calibration seeds that overlap the seeds
    stated by a model-made reference are refused (SPEC 10: disjoint seeds)."""
    m, _ = tiny
    with pytest.raises(ValueError, match="neither a shipped reference"):
        C.resolve_reference("no_such_reference")
    om = np.array([1.0, 2.0, 4.0, 8.0])
    p = C.write_reference(tmp_path / "r.csv", om, -20 + 0 * om, "test", seeds=(0, 10))
    ref = C.read_reference(p)
    assert ref.seeds == (0, 10)
    with pytest.raises(ValueError, match="overlap"):
        C.calibrate(m, ref, band=(1.5, 8), seeds=3, seed_start=8, iterations=0)


# -- gradient -----------------------------------------------------------------------------
def test_kernel_loss_and_gradient_match_the_scan_and_finite_differences(tiny):
    """The calibration loss through the kernel and its forward-mode gradient w.r.t.
    log dvar and log w_f (fit_filter on): independent references (1) central finite
    differences of the same loss, the same seeds (h = 1e-5 in the log parameters:
    asserted 1e-8 relative, measured 6e-11 and 7e-11), (2) the remnant scan (RemnantModel:
    its own reduced ZOH discretisation and K_e/K_1 solve) at the same point and seeds: the
    loss to 1e-11 relative (measured 3e-15: the two differ by rounding), the scan's
    reverse-mode gradient to 1e-10 (measured 1.4e-14).  Not zero (dB^2 per unit log dvar)."""
    m, ref = tiny
    rw, rd = _ref_args(ref, GBAND)
    f, args = m.value_and_grad_fn(GSEEDS, fit_filter=True, mode="forward")
    theta = jnp.array(THETA)
    v, g = f(theta, *args, rw, rd)[:2]
    v, g = float(v), np.asarray(g)
    assert abs(g[0]) > 1.0 and abs(g[1]) > 1.0
    h = 1e-5
    for i in range(2):
        e = jnp.zeros(2).at[i].set(h)
        fd = (float(f(theta + e, *args, rw, rd)[0]) - float(f(theta - e, *args, rw, rd)[0])) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-8), i
    vs, gs = _scan_loss("1/(0)", ref, GBAND, GSEEDS)(theta)
    assert v == pytest.approx(float(vs), rel=1e-11)
    np.testing.assert_allclose(g, np.asarray(gs), rtol=1e-10)


def test_reverse_mode_gradient_matches_finite_differences(tiny):
    """Reverse mode (one vjp through the kernel, the scan checkpointed per DFT block),
    fit_filter off: d loss / d log dvar equals the central finite difference of the same
    loss, the same seeds (h = 1e-5: asserted 1e-8 relative; independent reference: the
    loss's own values), and the w_f component is exactly zero (w_f held by stop_gradient).
    Forward mode's agreement with the same differences is the test above; measured, the two
    modes agree to 3e-16."""
    m, ref = tiny
    rw, rd = _ref_args(ref, GBAND)
    theta = jnp.array(THETA)
    f, args = m.value_and_grad_fn(GSEEDS, fit_filter=False, mode="reverse")
    v, g = f(theta, *args, rw, rd)[:2]
    assert float(g[1]) == 0.0 and abs(float(g[0])) > 1.0
    h = 1e-5
    e = jnp.array([h, 0.0])
    fd = (float(f(theta + e, *args, rw, rd)[0]) - float(f(theta - e, *args, rw, rd)[0])) / (2 * h)
    assert float(g[0]) == pytest.approx(fd, rel=1e-8)


def test_second_calibration_does_not_recompile(tiny):
    """A second calibration with the same shapes reuses the compiled step (optax-style
    no-recompile check: the jitted function's cache holds one entry)."""
    m, ref = tiny
    kw = dict(band=GBAND, seeds=2, iterations=3)
    r1 = C.calibrate(m, ref, dvar0=1.0, **kw)
    r2 = C.calibrate(m, ref, dvar0=0.5, **kw)
    _, step, _ = m.lbfgs_step_fn(GSEEDS)
    assert step._cache_size() == 1
    assert r1["loss"] < r1["loss_initial"] and r2["loss"] < r2["loss_initial"]
    assert r1["task"] == "remnant_rate" and r1["gradient"].startswith("forward")
    # Adam, the optional optimizer, also lowers the loss (the compiled loss and gradient L-BFGS
    # started from: no further compile)
    r3 = C.calibrate(m, ref, dvar0=1.0, optimizer="adam", learning_rate=0.1, **kw)
    vg, _ = m.value_and_grad_fn(GSEEDS)
    assert vg._cache_size() == 1
    assert r3["loss"] < r3["loss_initial"] and r3["optimizer"].startswith("adam")


# -- recovery --------------------------------------------------------------------------------
@pytest.mark.parametrize("plant, factor", [("1/(0)", 3.0), ("1/(0)^2", 1 / 3.0)])
def test_recovery_through_the_cli(plant, factor, tmp_path):
    """A reference made by ``jaxfid remnant`` at dvar = 0.5 (seeds 0..63) is recovered by
    ``jaxfid calibrate`` (seeds 1_000_000..1_000_031, disjoint) within 5% from a start a
    factor 3 away.  Independent reference: the dvar the reference was made with.

    The band is widened to 0.3-60 rad/s: the fitted level's seed-to-seed scatter is set
    by record length x bandwidth; at these seed counts it is about 1.3% rms
    (docs/remnant.md), so 5% is about 4 sigma (measured +1.0% and +0.9%: one draw, not
    the claim; docs/remnant.md says so).  calibrate's defaults (16 seeds, 0.3-10 rad/s)
    scatter by 3.5% rms, too much for a 1% test.
    """
    true = 0.5
    rdir, cdir = tmp_path / "ref", tmp_path / "cal"
    assert cli.main(["remnant", "--plant", plant, "--dvar", str(true), "--seeds", "64", "--out", str(rdir)]) == 0
    csv = rdir / "remnant_psd.csv"
    ref = C.read_reference(csv)
    assert ref.seeds == (0, 64)
    rc = cli.main(["calibrate", "--plant", plant, "--reference", str(csv), "--out", str(cdir), "--band", "0.3", "60",
                   "--seeds", "32", "--iterations", "12", "--dvar0", str(true * factor)])
    assert rc == 0
    res = json.loads((cdir / "calibration.json").read_text())
    assert res["dvar"] == pytest.approx(true, rel=0.05)
    assert res["dvar0"] == pytest.approx(true * factor)
    assert res["seeds"] == {"start": 1_000_000, "count": 32}
    assert res["band"] == [0.3, 60.0] and res["iterations"] >= 2
    assert res["loss"] < 0.2 * res["loss_initial"]
    assert "reference" in res and "w_f" not in res
    assert (cdir / "calibration.png").stat().st_size > 10_000


def test_cli_fit_filter_and_bad_input(tmp_path, capsys):
    """``--fit-filter`` writes w_f; bad input exits 2 with a message naming the
    parameter or file (independent: the issue's "Bad input" list)."""
    out = tmp_path / "ff"
    rc = cli.main(["calibrate", "--plant", "1/(0)", "--reference", "first_order", "--out", str(out), "--fit-filter",
                   "--band", "1.5", "40", "--seeds", "2", "--iterations", "2", *TINY_CLI])
    assert rc == 0
    res = json.loads((out / "calibration.json").read_text())
    assert "w_f" in res and res["fit_filter"] and res["w_f"] != 10.0
    capsys.readouterr()
    cases = [
        (["remnant", "--plant", "1/(0)", "--dvar", "0", "--seeds", "1", "--out", str(tmp_path)], "dvar"),
        (["remnant", "--plant", "1/(0)", "--dvar", "-2", "--seeds", "1", "--out", str(tmp_path)], "dvar"),
        (["remnant", "--plant", "1/(0", "--dvar", "1", "--seeds", "1", "--out", str(tmp_path)], "plant"),
        (["calibrate", "--plant", "1/(0)", "--reference", "first_order", "--out", str(tmp_path), "--dvar0", "0"],
         "dvar0"),
        (["calibrate", "--plant", "1/(0)", "--reference", "first_order", "--out", str(tmp_path), "--band", "0.05",
          "10"], "remnant_first_order.csv"),
        (["calibrate", "--plant", "x/(0)", "--reference", "first_order", "--out", str(tmp_path)], "plant"),
    ]
    for argv, word in cases:
        assert cli.main(argv) == 2
        assert word in capsys.readouterr().err

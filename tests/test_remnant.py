"""Tests of the single-axis remnant study (jaxfid.studies.remnant; SPEC 10, paper Figs. 4-7).

Each test names its independent reference in its docstring.
"""

from __future__ import annotations

import control
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from jaxfid.studies import remnant as R
from jaxfid.model import visual_cue as V

PLANTS = ("1/(0)", "1/s^2")


def _small(plant="1/(0)", **kw):
    """A short record: 2 s settle + 3 half-overlapping 1024-step segments (10.24 s)."""
    kw = dict(dict(plant=plant, nperseg=1024, segments=3, settle=2.0), **kw)
    return R.build(**kw)


@pytest.fixture(scope="module")
def small_1s():
    return _small("1/(0)")


# -- the K_e, K_1 solve ---------------------------------------------------------------------
@pytest.mark.parametrize("plant", PLANTS)
def test_gains_give_crossover_and_margin_independently(plant):
    """K_e, K_1 give |L(j2)| = 1 and PM = 40 deg.

    Independent reference: python-control, the delay as ``control.pade(tau0, 12)``, the
    loop assembled with ``control.feedback`` and evaluated by
    ``control.frequency_response``; closed-loop poles from ``control.feedback(L, 1)``.
    """
    task = R.RemnantTask(plant=plant)
    d = R.solve_gains(task)
    s = control.tf("s")
    yc = control.tf([1], [1, 0]) if plant == "1/(0)" else control.tf([1], [1, 0, 0])
    ynm = control.tf([100], [1, 2 * 0.707 * 10, 100])
    ypf = d["K_1"] if d["pf_form"] == "gain" else d["K_1"] / (s + task.pf_pole)
    num, den = control.pade(task.tau0, 12)
    L = d["K_e"] * control.tf(num, den) * control.feedback(ynm, ypf) * yc
    fr = control.frequency_response(L, [task.crossover])
    mag, ph = float(np.abs(fr.complex[0])), float(np.degrees(np.angle(fr.complex[0])))
    assert mag == pytest.approx(1.0, abs=1e-8)
    assert ((180 + ph + 180) % 360 - 180) == pytest.approx(40.0, abs=1e-6)
    # the library's report agrees and the design is the one SPEC 10 asks for
    assert d["crossover_rad_s"] == pytest.approx(2.0, rel=1e-9)
    assert d["phase_margin_deg"] == pytest.approx(40.0, abs=1e-6)
    assert d["pf_form"] == ("gain" if plant == "1/(0)" else "lag")
    poles = control.poles(control.feedback(L, 1))
    assert np.max(poles.real) < 0
    assert d["spectral_radius"] < 1


def test_pf_pole_one_is_refused_for_1_over_s2():
    """Y_PF = K_1/(s+1) cannot give 40 deg with a stable loop for 1/s^2.

    Independent reference: python-control's poles of the Pade-delayed closed loop at the
    only root K_1 ~ 244 of the phase condition (computed here by bisection).
    """
    import scipy.optimize

    s = control.tf("s")
    ynm = control.tf([100], [1, 14.14, 100])
    w = 2.0

    def pm(k1):
        g = np.exp(-0.4j) * (100 / ((2j) ** 2 + 14.14 * 2j + 100)) / (2j) ** 2
        g = g / (1 + 100 / ((2j) ** 2 + 14.14 * 2j + 100) * k1 / (2j + 1))
        return (np.degrees(np.angle(g)) + 360) % 360 - 180 - 40

    k1 = scipy.optimize.brentq(pm, 10, 1e4)
    num, den = control.pade(0.2, 12)
    L0 = control.tf(num, den) * control.feedback(ynm, k1 / (s + 1)) / s ** 2
    ke = 1 / abs(control.frequency_response(L0, [w]).complex[0])
    assert np.max(control.poles(control.feedback(ke * L0, 1)).real) > 0
    with pytest.raises(ValueError, match="pf_pole"):
        R.solve_gains(R.RemnantTask(plant="1/s^2", pf_pole=1.0))


def test_plant_strings_shorthand_and_rational_agree():
    """'1/(0)^2' and '1/s^2' are one plant (independent: the two notations of SPEC 1)."""
    a = R.solve_gains(R.RemnantTask(plant="1/(0)^2"))
    b = R.solve_gains(R.RemnantTask(plant="1/s^2"))
    assert a["K_e"] == pytest.approx(b["K_e"], rel=1e-10)
    assert a["K_1"] == pytest.approx(b["K_1"], rel=1e-10)


# -- command ------------------------------------------------------------------------------
def test_sum_of_sines_is_documented_shelf():
    """Frequencies are integer multiples of 2 pi / 40.96 s, none a harmonic of another,
    the unit-amplitude shelf ends near 1.5 rad/s (independent: the numbers in the
    docstring)."""
    c = R.SumOfSines()
    w0 = 2 * np.pi / 40.96
    assert np.allclose(c.omega / w0, np.round(c.omega / w0))
    main = c.omega[np.asarray(c.amplitudes) == 1.0]
    assert main.max() == pytest.approx(1.687, abs=1e-3) and main.min() == pytest.approx(0.307, abs=1e-3)
    t = np.arange(0, 40.96, 0.005)
    assert np.allclose(c(t), c(t + 40.96), atol=1e-9)
    with pytest.raises(ValueError, match="harmonic"):
        R.SumOfSines(harmonics=(2, 4), amplitudes=(1, 1))


# -- the scan ---------------------------------------------------------------------------------
def test_scan_matches_discrete_loop_from_python_control():
    """With the hold at one step and dvar -> 0, the scan's e equals the discrete loop
    e/c = 1/(1 + z^-D G_d(z)).

    Independent reference: ``control.c2d(..., 'zoh')`` of the continuous pilot+vehicle
    path built with ``control.feedback``, closed with a z^-40 delay and simulated by
    ``control.forced_response``.
    """
    m = R.build(plant="1/s^2", ts=0.005, dvar=1e-30, nperseg=256, segments=1, settle=4.0)
    d = m.design
    s = control.tf("s")
    ynm = control.tf([100], [1, 14.14, 100])
    G = d["K_e"] * control.feedback(ynm, d["K_1"] / (s + m.task.pf_pole)) / s ** 2
    Gd = control.c2d(control.ss(G), m.task.dt, "zoh")
    zD = control.ss(control.tf([1], [1] + [0] * m.task.n_delay, m.task.dt))
    S = control.feedback(control.ss([], [], [], [[1.0]], m.task.dt), zD * Gd)
    ref = np.asarray(control.forced_response(S, T=m.time, U=m.command).outputs)
    rec = m.simulate([0])
    got = np.asarray(rec.e)[0]
    assert np.max(np.abs(got - ref)) < 1e-9 * np.max(np.abs(ref))


def test_scan_cue_is_visual_cue_run(small_1s):
    """Inside the loop the cue behaves exactly like ``visual_cue.run`` with
    ``noise_key(seed, channel)`` (independent reference: the standalone cue model applied
    to the loop's own displayed error)."""
    rec = small_1s.simulate([3, 7])
    t = small_1s.task
    params = V.CueParams(jnp.asarray(t.dvar), jnp.asarray(t.w_f), t.dt, t.n_hold, t.clip)
    for i, seed in enumerate((3, 7)):
        xh, _ = V.run(params, V.noise_key(seed, t.channel), rec.e[i])
        assert np.max(np.abs(np.asarray(xh) - np.asarray(rec.e_hat[i]))) < 1e-12


def test_homogeneity_doubling_command_doubles_remnant(small_1s):
    """Doubling the command doubles n_eff exactly (to 1e-10) for fixed seeds, so the
    normalised PSD is unchanged: the paper's "scales with the mean square of the
    displayed error" follows from the structure (the loop is linear in c given the
    noise multipliers).  Independent reference: the record at amplitude 1, times 2."""
    seeds = [0, 1, 2]
    a = small_1s.simulate(seeds, amplitude=1.0)
    b = small_1s.simulate(seeds, amplitude=2.0)
    na, nb = np.asarray(a.n_eff), np.asarray(b.n_eff)
    assert np.max(np.abs(nb - 2 * na)) <= 1e-10 * np.max(np.abs(na))
    assert np.max(np.abs(na)) > 0.05
    t = small_1s.task
    _, pa = R.normalized_psd(a.e[:, t.n_skip:], a.n_eff[:, t.n_skip:], t.dt, t.nperseg)
    _, pb = R.normalized_psd(b.e[:, t.n_skip:], b.n_eff[:, t.n_skip:], t.dt, t.nperseg)
    assert np.max(np.abs(10 * np.log10(np.asarray(pb) / np.asarray(pa)))) < 1e-9


# -- PSD convention -----------------------------------------------------------------------------
def test_welch_matches_scipy(small_1s):
    """JAX Welch equals ``scipy.signal.welch`` (Hann, constant detrend, half overlap,
    density, one-sided) divided by 2 pi, on random data and on model records; the
    normalised PSD equals scipy's per seed divided by mean(e^2), averaged."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((3, 5000))
    om, P = R.welch(jnp.asarray(x), 0.005, 1000)
    f, Ps = scipy.signal.welch(x, fs=200.0, nperseg=1000)
    assert np.allclose(om, 2 * np.pi * f)
    assert np.allclose(np.asarray(P), Ps / (2 * np.pi), rtol=1e-12, atol=0)
    # the convention integrates to the variance (within the estimator's scatter)
    assert np.sum(np.asarray(P), axis=-1) * (om[1] - om[0]) == pytest.approx(x.var(axis=-1), rel=0.05)
    t = small_1s.task
    rec = small_1s.simulate([0, 1])
    e, ne = np.asarray(rec.e)[:, t.n_skip:], np.asarray(rec.n_eff)[:, t.n_skip:]
    om, Pn = R.normalized_psd(jnp.asarray(e), jnp.asarray(ne), t.dt, t.nperseg)
    f, Ps = scipy.signal.welch(ne, fs=1 / t.dt, nperseg=t.nperseg)
    ref = np.mean(Ps / (2 * np.pi) / np.mean(e ** 2, axis=-1, keepdims=True), axis=0)
    assert np.allclose(np.asarray(Pn), ref, rtol=1e-10)
    # and the jitted pipeline (psd_db) gives the same numbers
    om2, db = small_1s.psd_db([0, 1])
    assert np.allclose(db, 10 * np.log10(ref), atol=1e-9)


def test_open_loop_cue_level_matches_theory():
    """For a constant cue input, the normalised n_eff PSD is
    dvar ts/pi |F(jw)|^2 sinc^2(w ts/2) (one-sided per rad/s).

    Independent reference: the closed-form spectrum of held white noise of variance
    dvar (hold ts) through F(s) = w_f/(s+w_f), derived by hand, not by the library."""
    dt, N, dvar, wf = 0.005, 12, 0.7, 10.0
    params = V.CueParams(jnp.asarray(dvar), jnp.asarray(wf), dt, N, V.CLIP)
    import jax

    x = jnp.ones(2 ** 15)
    _, ne = jax.vmap(lambda k: V.run(params, k, x))(jax.vmap(lambda s: V.noise_key(s, 0))(jnp.arange(8)))
    om, P = R.normalized_psd(jnp.ones((8, x.size)), ne, dt, 2048)
    ts = N * dt
    theory = dvar * ts / np.pi * np.sinc(om * ts / 2 / np.pi) ** 2 * wf ** 2 / (wf ** 2 + om ** 2)
    sel = (om > 1) & (om < 30)
    ratio_db = 10 * np.log10(np.asarray(P)[sel] / theory[sel])
    assert abs(ratio_db.mean()) < 0.15
    assert np.sqrt(np.mean(ratio_db ** 2)) < 0.8


# -- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, match", [
    (dict(dvar=0.0), "dvar"),
    (dict(dvar=-1.0), "dvar"),
    (dict(plant="1/(0"), "plant"),
    (dict(plant="banana"), "plant"),
    (dict(plant="s^2/(1)"), "plant"),
    (dict(tau0=0.2013), "tau0"),
    (dict(ts=0.0613), "ts"),
    (dict(pf_form="pid"), "pf_form"),
])
def test_bad_task_input_names_parameter(kw, match):
    """Bad parameters raise ValueError naming the parameter (independent: the issue's
    "Bad input" list)."""
    with pytest.raises(ValueError, match=match):
        R.RemnantTask(**kw)


def test_figures_run_headless(tmp_path):
    """Figs. 4-7 are written headless (Agg) in quick mode (python-control's
    run-the-examples practice: the figure code runs in CI on a small seed count): the
    data computed by the study layer, then drawn from its files by the plot layer."""
    from jaxfid.plots.remnant import FIGURE_NAMES, remnant_figures
    from jaxfid.studies.remnant_figures import remnant_figure_data

    remnant_figure_data(tmp_path / "data", seeds=2, quick=True)
    paths = remnant_figures(tmp_path / "data", tmp_path)
    assert [p.name for p in paths] == list(FIGURE_NAMES)
    assert all(p.stat().st_size > 20_000 for p in paths)

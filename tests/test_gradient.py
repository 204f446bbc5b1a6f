"""Gradients of the fidelity metric (issue 16 item 1, jaxfid.studies.gradient).

References, each independent of the code under test:

* the parametric system's arrays at other parameter values against the numpy build
  (python-control realisation, scipy's expm: jaxfid.discrete.build_discrete) of the
  configuration with those values written into its shorthand / fields;
* the jnp metric twin against the numpy ensemble_metric;
* the JAX path's metric at the configuration's values against the numpy path
  (jaxfid.studies.study.evaluate: Table 3's);
* forward-mode derivatives against central finite differences of the same JAX function on
  the same seeds (relative step 1e-4; measured agreement 1e-10 .. 3e-8, asserted 1e-6);
* reverse mode against forward mode (measured 1e-15 .. 1e-13, asserted 1e-8).

One short configuration (Table 3 configuration 2, 12 s after the lead-in, 4 seeds) shared
by the module: one compile each of the system, the value, the forward and the reverse
programs.
"""

import warnings
from dataclasses import replace

import numpy as np
import pytest

from jaxfid.config import table3_config

CFG = table3_config("2", duration=12.0)
SEEDS = 4
#: one parameter of each kind (motion gain, break, damping; cue noise variance; noise filter)
PARAMS = ["motion_gain_vertical", "motion_break_roll", "motion_zeta_lateral", "dvar_phi_e", "w_f"]


@pytest.fixture(scope="module")
def problem():
    from jaxfid.studies.gradient import GradientProblem

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a 12 s run: the metric's resolution warning
        return GradientProblem(CFG, SEEDS)


@pytest.fixture(scope="module")
def forward(problem):
    return problem.forward(PARAMS)


def test_parametric_system_equals_numpy_build_at_other_values():
    """The jnp system at changed parameters equals the numpy build of the configuration
    with those values in its shorthand (motion filters) and fields (w_f, dvar)."""
    import jax

    from jaxfid.kernel.parametric import build_parametric

    ps = build_parametric(CFG)
    f = jax.jit(ps.system)
    full = lambda **kw: {k: np.float64(kw.get(k, v)) for k, v in ps.values.items()}
    at = dict(motion_gain_vertical=0.2, motion_break_vertical=1.1, motion_zeta_vertical=0.6, motion_gain_roll=0.3,
              motion_break_roll=0.7, w_f=7.5, dvar_phi_e=0.2, dvar_hdot_e=0.05)
    got = f(full(**at))
    mo = dict(CFG.motion_overrides)
    mo.update(vertical="0.2(0)^2/[0.6,1.1]", roll="0.3(0)/(0.7)")
    dv = list(CFG.dvar)
    dv[0], dv[4] = 0.2, 0.05
    ref = build_parametric(replace(CFG, motion_overrides=tuple(sorted(mo.items())), w_f=7.5, dvar=tuple(dv))).reference
    for name in ("M", "Cw", "Mrec", "dvar"):
        a, b = np.asarray(getattr(got, name)), np.asarray(getattr(ref, name))
        assert a.shape == b.shape, name
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max(), err_msg=name)
    for a, b in zip(got.Mh, ref.Mh):
        np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=1e-12 * np.abs(b).max())


def test_jnp_metric_equals_numpy():
    """The jnp ensemble metric twin equals jaxfid.estimate.metric.ensemble_metric."""
    from jaxfid.config import BAND, METRIC_OMEGA
    from jaxfid.estimate.metric import ensemble_metric
    from jaxfid.estimate.metric_jax import ensemble_metric_jnp

    rng = np.random.default_rng(0)
    B, nf = 6, METRIC_OMEGA.size
    d = rng.standard_normal((B, 4, nf, 2))
    dn = d + 0.3 * rng.standard_normal(d.shape)
    alive = np.array([1, 1, 0, 1, 1, 1], bool)
    cx = lambda a: a[..., 0] + 1j * a[..., 1]
    ref = ensemble_metric(cx(d[:, :2]), cx(d[:, 2:]), alive, cx(dn[:, :2]), cx(dn[:, 2:]), np.ones(B, bool),
                          METRIC_OMEGA, BAND)
    v, per = ensemble_metric_jnp(d, alive, ref["hqsf_nominal"], METRIC_OMEGA, BAND)
    assert float(v) == pytest.approx(ref["metric"], rel=1e-13)
    np.testing.assert_allclose(np.asarray(per), [ref["metric_roll"], ref["metric_heave"]], rtol=1e-13)


def test_value_equals_numpy_path(problem):
    """At the configuration's own parameters the JAX path's metric is the numpy path's
    (jaxfid.studies.study.evaluate, Table 3's) to rounding (the two expm differ in the last
    digits: measured 1.1e-13 relative)."""
    from jaxfid.studies.study import evaluate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s, _ = evaluate(CFG, SEEDS)
    r = problem.value()
    assert r.value == pytest.approx(s.metric, rel=1e-10)
    for a, v in s.metric_by_axis:
        assert r.per_axis[a] == pytest.approx(v, rel=1e-10)


def test_forward_matches_central_differences(problem, forward):
    """Every parameter kind: the jvp derivative against central differences of the same
    JAX metric on the same seeds, relative step 1e-4 (measured agreement 1e-10 to 3e-8)."""
    assert set(forward.grad) == set(PARAMS)
    for k in PARAMS:
        v = problem.ps.values[k]
        h = 1e-4 * v
        fd = (problem.value({k: v + h}).value - problem.value({k: v - h}).value) / (2 * h)
        assert forward.grad[k] == pytest.approx(fd, rel=1e-6, abs=1e-9), k
        assert forward.params[k] == v


def test_reverse_equals_forward(problem, forward):
    """One vjp (the scan checkpointed per DFT block) gives the jvps' gradient to 1e-8."""
    r = problem.reverse(PARAMS)
    assert r.value == forward.value
    for k in PARAMS:
        assert r.grad[k] == pytest.approx(forward.grad[k], rel=1e-8), k


def test_non_finite_gradient_names_parameter_and_seeds(problem, forward):
    """A non-finite gradient is an error naming each such parameter and the seeds whose
    tangents are not finite, never a NaN in the result; dvar = 0 (sqrt(dvar) has an
    infinite derivative there) is refused before any run."""
    with pytest.raises(ValueError, match=r"dvar_phi_e = 0.0: the cue noise scales with sqrt\(dvar\)"):
        problem.forward(PARAMS, {"dvar_phi_e": 0.0})
    import jax.numpy as jnp

    x = np.array([problem.ps.values[k] for k in PARAMS])
    out, _, (alive, env) = problem._tangents(tuple(PARAMS), jnp.asarray(x), jnp.eye(len(PARAMS)))
    ok, uf = problem._mask(alive, env)
    grads = list(forward.grad.values())
    grads[3] = float("nan")
    with pytest.raises(ValueError, match=r"^dvar_phi_e: the gradient is not finite \(nan\); seeds with non-finite "
                                         r"tangents: \[1, 3\]$"):
        problem._finish(tuple(PARAMS), x, out, (ok, uf), (forward.value, np.zeros(2)), grads, "forward", 0.0,
                        lambda i: [1, 3] if i == 3 else [])


def test_delay_differences_against_numpy_path(problem):
    """del_v's one-step differences are differences of the numpy path's metric."""
    from jaxfid.studies.study import evaluate

    up, down = problem.delay_difference("del_v")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = {k: evaluate(replace(CFG, del_v=CFG.del_v + k * CFG.dt), SEEDS)[0].metric for k in (-1, 0, 1)}
    assert up == pytest.approx(m[1] - m[0], rel=1e-8, abs=1e-12)
    assert down == pytest.approx(m[0] - m[-1], rel=1e-8, abs=1e-12)


@pytest.mark.parametrize("cfg,param,msg", [
    (table3_config("nominal"), "motion_gain_roll", "no gain"),
    (table3_config("13"), "motion_break_vertical", "no gain"),
    (table3_config("2"), "motion_zeta_roll", "first order"),
    (table3_config("2"), "motion_gain_pitch", "no motion axis 'pitch'"),
    (table3_config("2", noise=False), "dvar_phi_e", "no cue noise"),
    (table3_config("2", cues=False), "w_f", "no cue models"),
    (table3_config("2"), "dvar_theta_e", "no cue channel 'theta_e'"),
    (table3_config("2"), "K_PF", "not a continuous simulator parameter"),
])
def test_refuses_parameters_the_configuration_lacks(cfg, param, msg):
    from jaxfid.studies.gradient import metric_and_gradient

    with pytest.raises(ValueError, match=param) as e:
        metric_and_gradient(cfg, [param], 4)
    assert msg in str(e.value)


def test_refuses_bad_mode_metric_seeds():
    from jaxfid.studies.gradient import metric_and_gradient

    with pytest.raises(ValueError, match="mode"):
        metric_and_gradient(CFG, ["w_f"], 4, mode="sideways")
    with pytest.raises(ValueError, match="metric"):
        metric_and_gradient(CFG, ["w_f"], 4, metric="metric_median")
    with pytest.raises(ValueError, match="seeds"):
        metric_and_gradient(CFG, ["w_f"], 1)
    with pytest.raises(ValueError, match="twice"):
        metric_and_gradient(CFG, ["w_f", "w_f"], 4)


def test_metric_paper_mean_value_and_forward_against_differences():
    """metric='metric_paper': the mean over seeds of the paired per-seed values equals the
    numpy path's per-seed values' mean (jaxfid.estimate.paper_metric on evaluate()'s Welch
    spectra; measured 3.4e-13 relative), and its jvp derivatives the central differences
    (relative step 1e-4; measured 8e-10 and 3e-9)."""
    from jaxfid.estimate.paper_metric import per_seed_paper_metric
    from jaxfid.studies.gradient import GradientProblem
    from jaxfid.studies.study import evaluate

    cfg = replace(CFG, duration=20.0)  # two 10 s Welch segments
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = GradientProblem(cfg, SEEDS, metric="metric_paper")
        _, r = evaluate(cfg, SEEDS)
    v = per_seed_paper_metric(r.welch_cu[0], r.welch_cc[0], r.alive[0], r.welch_cu[1], r.welch_cc[1], r.alive[1],
                              r.welch_omega, omega=r.omega)
    names = ["motion_gain_vertical", "dvar_hdot_e"]
    g = p.forward(names)
    assert g.value == pytest.approx(np.nanmean(v), rel=1e-10)
    for k in names:
        x = p.ps.values[k]
        h = 1e-4 * x
        fd = (p.value({k: x + h}).value - p.value({k: x - h}).value) / (2 * h)
        assert g.grad[k] == pytest.approx(fd, rel=1e-6), k


def test_cli_gradient_refuses_bad_input(tmp_path, capsys):
    """``jaxfid gradient``: one of --config/--preset; a parameter the configuration lacks is
    named (before any simulation)."""
    from jaxfid.cli import main

    assert main(["gradient", "--preset", "2", "--config", "2", "--out", str(tmp_path)]) == 2
    assert "exactly one of --config" in capsys.readouterr().err
    assert main(["gradient", "--preset", "2", "--params", "motion_zeta_roll", "--out", str(tmp_path)]) == 2
    assert "motion_zeta_roll: the roll filter '0.25(0)/(0.81)' is first order" in capsys.readouterr().err
    assert main(["gradient", "--preset", "nominal", "--params", "motion_gain_vertical", "--out", str(tmp_path)]) == 2
    assert "motion_gain_vertical" in capsys.readouterr().err

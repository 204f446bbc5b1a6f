"""Platform excursions with their derivatives from the gradient pass (issue 16 items 2-3:
``GradientProblem(platform=True)``, :func:`jaxfid.studies.gradient.platform_statistics`).

References, each independent of the code under test:

* the parametric (jnp) platform map ``Mplat`` at other parameter values against the numpy
  build of the configuration with those values written into its shorthand
  (:func:`jaxfid.task.platform.platform_rows`, python-control's realisation);
* the excursions of the JAX pass against the numpy path's (:func:`jaxfid.studies.engine.simulate`
  with ``platform=True``, the system from :func:`jaxfid.discrete.build_discrete`);
* forward-mode derivatives of the per-seed-worst max, the RMS and the smooth (log-sum-exp)
  max against central finite differences of the same function on the same seeds (relative
  step 1e-4; measured agreement 2e-11 .. 1e-7 on the excursions a parameter drives, up to
  2e-5 on the 1e-5-sized cross couplings; asserted rel 1e-5 with abs 1e-6 x the excursion);
* the log-sum-exp's bounds max <= smooth_max <= max + tau log(seeds) and its derivative, the
  softmax mean of the seeds' derivatives, on synthetic arrays (closed form).

One short configuration (Table 3 configuration 2, 12 s after the lead-in, 4 seeds): one
compile each of the value and the forward programs with the platform on (12-26 s each at load
2-3, 50-60 s at load 10, on the 2-core VM: the module's first tests carry them, as in
tests/test_gradient.py).
"""

import warnings
from dataclasses import replace

import numpy as np
import pytest

from jaxfid.config import table3_config

CFG = table3_config("2", duration=12.0)
SEEDS = 4
PARAMS = ["motion_gain_vertical", "motion_break_vertical", "motion_gain_roll"]
SCALE = {"vertical.displacement": 2.0, "roll.angle": 0.1}
QUANT = ("vertical.displacement", "roll.angle", "vertical.velocity")


@pytest.fixture(scope="module")
def problem():
    from jaxfid.studies.gradient import GradientProblem

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return GradientProblem(CFG, SEEDS, platform=True, platform_scale=SCALE)


@pytest.fixture(scope="module")
def forward(problem):
    return problem.forward(PARAMS)


def test_parametric_platform_map_equals_numpy_build_at_other_values():
    import jax

    from jaxfid.kernel.parametric import build_parametric

    ps = build_parametric(CFG)
    full = lambda **kw: {k: np.float64(kw.get(k, v)) for k, v in ps.values.items()}
    at = dict(motion_gain_vertical=0.2, motion_break_vertical=1.1, motion_zeta_vertical=0.6, motion_gain_roll=0.3,
              motion_break_roll=0.7, motion_gain_lateral=0.6)
    got = np.asarray(jax.jit(ps.system)(full(**at)).Mplat)
    mo = dict(CFG.motion_overrides)
    mo.update(vertical="0.2(0)^2/[0.6,1.1]", roll="0.3(0)/(0.7)", lateral="0.6(0)^2/[0.707,0.9]")
    ref = np.asarray(build_parametric(replace(CFG, motion_overrides=tuple(sorted(mo.items())))).reference.Mplat)
    assert got.shape == ref.shape == (1, ref.shape[1], 8)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_excursions_equal_numpy_path(problem):
    from jaxfid.studies.engine import simulate

    r = simulate([CFG], np.arange(SEEDS), platform=True)
    p = problem.value().platform
    names = [q.name for q in r.platform]
    assert p["names"] == names
    np.testing.assert_allclose(p["per_seed"]["max"], r.platform_max[0], rtol=1e-9)
    np.testing.assert_allclose(p["per_seed"]["rms"], r.platform_rms[0], rtol=1e-9)
    for i, q in enumerate(names):
        assert p["max"][q] == pytest.approx(r.platform_max[0][:, i].max(), rel=1e-9)
        assert p["rms"][q] == pytest.approx(np.sqrt(np.mean(r.platform_rms[0][:, i] ** 2)), rel=1e-9)


def test_excursion_gradients_match_central_differences(problem, forward):
    pl = forward.platform
    x0 = problem.ps.values
    for k in PARAMS:
        h = 1e-4 * x0[k]
        up, dn = problem.value({k: x0[k] + h}).platform, problem.value({k: x0[k] - h}).platform
        for st in ("max", "rms", "smooth_max"):
            for q in QUANT:
                fd = (up[st][q] - dn[st][q]) / (2 * h)
                assert pl[f"grad_{st}"][q][k] == pytest.approx(fd, rel=1e-5, abs=1e-6 * pl["max"][q]), (k, st, q)
        # the per-seed derivatives: the worst seed's is the max's (a.e.)
        i = pl["names"].index("vertical.displacement")
        worst = int(np.argmax(pl["per_seed"]["max"][:, i]))
        assert pl["grad_max"]["vertical.displacement"][k] == pytest.approx(pl["per_seed"]["d_max"][k][worst, i], rel=1e-12)
    assert forward.value == pytest.approx(problem.value().value, rel=1e-12)  # the metric from the same pass


def test_smooth_max_bounds_and_derivative_closed_form():
    import jax
    import jax.numpy as jnp

    from jaxfid.studies.gradient import platform_statistics

    rng = np.random.default_rng(3)
    pm = rng.uniform(1.0, 2.0, (16, 3))
    sq = rng.uniform(1.0, 4.0, (16, 3))
    ok = np.ones(16, bool)
    ok[5] = False
    pm[5] = 50.0  # a diverged seed: left out
    for T in (0.02, 0.2):
        mx, rms, sm = (np.asarray(a) for a in platform_statistics(pm, sq, ok, 100, T, np.full(3, 2.0)))
        np.testing.assert_allclose(mx, pm[ok].max(axis=0))
        np.testing.assert_allclose(rms, np.sqrt(sq[ok].mean(axis=0) / 100))
        assert np.all(sm >= mx) and np.all(sm <= mx + T * 2.0 * np.log(15) + 1e-12)
        tau = T * 2.0
        w = np.exp(pm[ok] / tau) / np.exp(pm[ok] / tau).sum(axis=0)  # softmax over the kept seeds
        g = jax.grad(lambda a: platform_statistics(a, sq, ok, 100, T, np.full(3, 2.0))[2][1])(jnp.asarray(pm))
        np.testing.assert_allclose(np.asarray(g)[ok, 1], w[:, 1], rtol=1e-10)
        assert np.asarray(g)[5, 1] == 0.0 and np.all(np.asarray(g)[:, [0, 2]] == 0.0)
    with pytest.raises(ValueError, match="temperature: must be > 0"):
        platform_statistics(pm, sq, ok, 100, 0.0)


def test_platform_bad_input(problem):
    with pytest.raises(ValueError, match=r"platform_scale: unknown excursion\(s\) \['pitch.angle'\]"):
        problem.value(platform_scale={"pitch.angle": 1.0})
    with pytest.raises(ValueError, match=r"platform_scale\.roll\.angle: must be a finite number > 0"):
        problem.value(platform_scale={"roll.angle": -1.0})

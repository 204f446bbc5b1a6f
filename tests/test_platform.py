"""Platform excursions (issue 16 item 2): each motion filter W(s) realised as W/s^j on
its own states, reduced in the scan.

References: python-control's frequency response of W(s)/s^j (the realisation's rows);
scipy.signal.dlsim of the ZOH discretisation (scipy.signal.cont2discrete) of W(s)/s^j
driven by the recorded motion signal delayed by del_m (the rollout holds the delay line's
output over each step, so the two agree to rounding); numpy's max and RMS over the records
(the in-scan reductions).
"""

import numpy as np
import pytest
import scipy.signal

import control

import jaxfid
from jaxfid.studies.engine import simulate
from jaxfid.task.builder import build_network, motion_filters
from jaxfid.task.platform import platform_quantities, platform_rows, excursion_unit
from jaxfid.task.schema import TaskError, load_task, task_from_dict

MOTION_SIGNALS = ("hddot", "yddot", "p")


def _with_records(name, **kw):
    """A Table 3 configuration whose task also records the motion signals (the lsim inputs)."""
    task = load_task("bo105_hover")
    recs = tuple(task.raw["records"]) + MOTION_SIGNALS
    return jaxfid.table3_config(name, task_params=(("records", list(recs)),), **kw)


def test_rows_are_W_over_s_power_python_control():
    """C A^-j (sI - A)^-1 B of the loop's own realisation equals W(s)/s^j (python-control's
    frequency response of the transfer function), for every Table 1 filter and order."""
    task = load_task("bo105_hover")
    om = np.array([0.05, 0.3, 1.0, 4.0, 20.0])
    for preset in ("large", "small", "perfect", "static"):
        W = motion_filters(task, preset)
        net = build_network(task, motion=preset, placeholder=1.0)
        core = net.core(delays="port", cues="off", zero_delays="port")
        pq = platform_quantities(task, W)
        C, D = platform_rows(task, net, core, pq)
        for r, q in enumerate(pq):
            mc = next(m for m in task.motion if m.name == q.channel)
            iu = core.input_index(f"{mc.signal}_m")
            if not q.available:
                assert preset == "perfect" and q.order > 0 and "pole at the origin" in q.reason
                assert not np.any(C[r]) and not np.any(D[r])
                continue
            ref = control.frequency_response(W[q.channel] / control.tf([1, 0], [1]) ** q.order, om)
            ref = np.asarray(ref.frdata).reshape(-1)  # W(jw) / (jw)^j
            # the row's response to the motion signal (its input: the delay port's output)
            got = np.array([C[r] @ np.linalg.solve(1j * w * np.eye(core.A.shape[0]) - core.A, core.B[:, iu])
                            + D[r, iu] for w in om])
            np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)
    assert excursion_unit("ft/s^2", 2) == "ft" and excursion_unit("rad/s", 1) == "rad"


def test_excursions_against_dlsim_and_numpy():
    """Records of the excursions (configurations 2 and 1: small and large motion, del_m =
    0.05 s, cue noise on) against dlsim of W/s^j driven by the recorded signal delayed by del_m; the in-scan
    max |.| and RMS against numpy on those records."""
    cfgs = [_with_records("2", duration=6.0), _with_records("1", duration=6.0)]
    seeds = np.arange(2)
    r = simulate(cfgs, seeds, records=True, platform=True)
    task = cfgs[0].task_model()
    steps = r.records["time"].size
    for (k, cfg), (i, q) in ((a, b) for a in enumerate(cfgs) for b in enumerate(r.platform)):
        W = motion_filters(task, cfg.motion)
        nm = int(round(cfg.del_m / cfg.dt))
        assert q.available
        rec = r.records["platform:" + q.name][k]  # (B, steps)
        mc = next(m for m in task.motion if m.name == q.channel)
        sig = r.records[mc.signal][k]
        u = np.concatenate([np.zeros((sig.shape[0], nm)), sig[:, :steps - nm]], axis=1)  # s(t - del_m), 0 before
        G = control.tf2ss(W[q.channel] / control.tf([1, 0], [1]) ** q.order) if q.order else control.ss(W[q.channel])
        Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((G.A, G.B, G.C, G.D), cfg.dt, method="zoh")
        for b in range(len(seeds)):
            _, y, _ = scipy.signal.dlsim((Ad, Bd, Cd, Dd, cfg.dt), u[b])
            scale = np.abs(y).max()
            np.testing.assert_allclose(rec[b], y[:, 0], rtol=0, atol=1e-9 * scale, err_msg=q.name)
        np.testing.assert_allclose(r.platform_max[k, :, i], np.abs(rec).max(axis=1), rtol=1e-12, err_msg=q.name)
        np.testing.assert_allclose(r.platform_rms[k, :, i], np.sqrt(np.mean(rec ** 2, axis=1)), rtol=1e-10, err_msg=q.name)


def test_perfect_and_static_motion():
    """Perfect motion (W = 1): the acceleration and rate are the vehicle's own, the
    integrals not available (NaN, with the reason); static motion (W = 0): every excursion
    is exactly zero.  Every other reduction is bit for bit that of the run without them."""
    cfgs = [jaxfid.table3_config("nominal", duration=4.0), jaxfid.table3_config("13", duration=4.0)]
    r = simulate(cfgs, np.arange(2), platform=True)
    names = [q.name for q in r.platform]
    assert names == ["vertical.acceleration", "vertical.velocity", "vertical.displacement", "lateral.acceleration",
                     "lateral.velocity", "lateral.displacement", "roll.rate", "roll.angle"]
    order = np.array([q.order for q in r.platform])
    assert np.array_equal(r.platform_available[0], order == 0)
    assert np.all(np.isnan(r.platform_max[0][:, order > 0])) and np.all(r.platform_max[0][:, order == 0] > 0)
    assert r.platform_available[1].all() and np.all(r.platform_max[1] == 0) and np.all(r.platform_rms[1] == 0)
    r0 = simulate(cfgs, np.arange(2))
    for f in ("C", "U", "rms_err", "max_err", "peak", "env", "alive", "diverge_step"):
        assert np.array_equal(getattr(r0, f), getattr(r, f)), f
    assert r0.platform_rms is None and r0.platform == ()


def test_kind_key_and_unit_default():
    """``[sensing.motion.<channel>].kind``: checked, defaulting from the signal's unit;
    a channel whose unit says neither has no platform outputs."""
    task = load_task("bo105_hover")
    assert [m.kind for m in task.motion] == ["force", "force", "rate"]
    raw = task.raw
    import copy
    bad = copy.deepcopy(raw)
    bad["sensing"]["motion"]["roll"]["kind"] = "angle"
    with pytest.raises(TaskError, match=r"sensing\.motion\.roll\.kind: expected one of \['force', 'rate'\]"):
        task_from_dict(bad)
    ok = copy.deepcopy(raw)
    ok["sensing"]["motion"]["lateral"]["kind"] = "rate"
    assert [m.kind for m in task_from_dict(ok).motion] == ["force", "rate", "rate"]
    nz = load_task("nieuwenhuizen2008_ks2")  # no units declared
    assert [m.kind for m in nz.motion] == [None]
    assert platform_quantities(nz, motion_filters(nz)) == ()


def test_folded_excursions_equal_their_own_product():
    """The excursions as extra rows of the step block's product (the lines they read, del_m.*,
    are step-read lines: ``KernelStatic.platform_lines``) equal those of their own product on
    every line's window, the path kept for a task whose excursions read a line the step map
    does not (forced here by naming such a line); the other reductions are bit for bit equal."""
    from dataclasses import replace

    import jax
    import jax.numpy as jnp

    from jaxfid.config import METRIC_OMEGA
    from jaxfid.discrete import prepare
    from jaxfid.kernel.rollout import kernel_static, rollout, seed_keys, shared_inputs

    cfg = jaxfid.table3_config("2", duration=4.0)
    prob = prepare((cfg,))
    lay = prob.layout
    sys_ = jax.tree_util.tree_map(jnp.asarray, prob.system)
    inp = shared_inputs(prob.commands, cfg.dt, lay.period, jnp.float64)
    keys = seed_keys(np.arange(4), lay.hold_channels)[None]
    st = kernel_static(lay, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip, platform=True,
                       records=True)
    assert st.platform_lines == (5, 6, 7) and set(st.platform_lines) <= set(lay.step_lines)  # del_m.*
    off = next(c for c in range(lay.n_wf + lay.n_rf) if c not in lay.step_lines)
    (ra, oa), (rb, ob) = (rollout(s, sys_, keys, inp) for s in (st, replace(st, platform_lines=st.platform_lines + (off,))))
    for f in ("plat_sq", "plat_max"):
        a, b = np.asarray(getattr(ra, f)), np.asarray(getattr(rb, f))
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=0, err_msg=f)
    np.testing.assert_allclose(np.asarray(oa), np.asarray(ob), rtol=0, atol=1e-12 * float(np.abs(np.asarray(ob)).max()))
    for f in ("dft", "sse", "maxerr", "peak", "env", "alive", "diverge_step"):
        assert np.array_equal(np.asarray(getattr(ra, f)), np.asarray(getattr(rb, f))), f

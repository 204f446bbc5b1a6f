"""Conformance suite (issue 23 item 7): the same properties on every built-in task and on
tasks generated here from python-control models (``tests/conformance_tasks.py``: a rate
plant, K/(s(s + a)) with a washout, a two-input two-output vehicle).  A new built-in task is
covered by adding its name to ``BUILTIN`` (``test_every_builtin_task_is_listed`` fails until
it is).

Properties, each against an independent reference, with its bound:

* **HQSF** (item 3): the noise-free, cues-off simulated U of each metric axis against the
  analytic cut-loop response applied to the simulated commands, U = sum_c H_c(j w) C_c
  (exact delays, ``Core.freqresp``; for a single-axis task this is |U/C| = the analytic
  HQSF), at every metric frequency.  Bound: the kernel is first order in dt (SPEC 11), so
  its relative error Q(dt) = U_sim / U - 1 = q dt + O(dt^2) and Q(dt) = 2 (Q(dt) - Q(dt/2))
  to O(dt^2): the test asks ``max |Q(dt)| <= HQSF_RICHARDSON * max |Q(dt) - Q(dt/2)| +
  HQSF_FLOOR`` (3 = 1.5 x the first-order factor 2) at dt = 5 ms against 2.5 ms, and
  ``max |Q(dt)| <= HQSF_MAX``.  A window that is not whole periods of a periodic forcing
  leaves a leakage error that does not shrink with dt (6-15% at the lowest frequency of
  ``nieuwenhuizen2008_ks2`` over its old 81.92 s run): the first inequality fails.
* **growth** (item 1): cues off, ``linear_verdict``'s growth against max Re of the
  continuous closed loop's eigenvalues (Pade order ``PADE``): within 2% at every task's
  nominal, and within ``growth_dt_bound`` (the shift of the dominant eigenvalue when every
  delay element lags half a step more, x1.25, plus 0.1 dt |lambda|) at dt = 5 and 2.5 ms
  on every setting tried (the paper's configurations 9 and 11 included); cues on, the dense eigenvalues of the period map
  against ARPACK on the step-by-step operator and against a power iteration of the
  one-step maps as the rollout applies them (sampling at k mod N = 0).
* **the window itself** (item 3): the kernel's windowed DFT equals numpy's DFT of its own
  records over the window (a cued task with noise, the window starting inside a hold
  period and a DFT block), and the per-step reference kernel sums the same window: 1e-12.
* **metric**: the nominal configuration against itself is exactly 0 (``jaxfid.evaluate``).
* **solved gains**: each crossover / phase-margin specification met on the loop it was
  solved on (``loop_margins``, exact delays): 1e-8 rad/s, 1e-6 deg.
* **margins**: the loop report's crossover, phase and gain margins against
  ``control.stability_margins`` on the same loop with Pade delays (order ``PADE``): 1e-6
  relative, 1e-3 deg, 1e-3 dB.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import control
import jaxfid
from conformance_tasks import GENERATED, PERIOD, write_generated
from jaxfid.config import SimConfig, table3_config
from jaxfid.discrete import build_discrete, network_for
from jaxfid.estimate.metric import metric_grid
from jaxfid.estimate.stability import linear_verdict, map_period, step_maps
from jaxfid.task.forcing import DFTWindowWarning, common_period
from jaxfid.task.schema import builtin_tasks, load_task

#: every built-in task (a new one: add its name)
BUILTIN = ("bo105_hover", "mcruer_precision", "nieuwenhuizen2008_ks2", "oh6a_hover", "remnant_accel", "remnant_rate")
TASKS = BUILTIN + tuple(GENERATED)
#: the time steps of the first-order checks
DT, DT2 = 0.005, 0.0025
#: Pade order of the continuous references (delays up to 0.32 s: phase error < 1e-12 at 3 rad/s)
PADE = 10
#: the HQSF bounds (module docstring)
HQSF_RICHARDSON = 3.0
HQSF_FLOOR = 1e-6
HQSF_MAX = 0.05
#: frequencies where sum_c |H_c C_c| is below this fraction of its largest value are not
#: compared (an aperiodic forcing's command spectrum has zeros: U/C is ill-conditioned there)
HQSF_MIN_LEVEL = 1e-3
#: the growth rate's dt bound (:func:`growth_dt_bound`)
GROWTH_LAG_FACTOR = 1.25
GROWTH_REL = 0.1


def test_every_builtin_task_is_listed():
    assert set(BUILTIN) == set(builtin_tasks())


@pytest.fixture(scope="module")
def task_paths(tmp_path_factory):
    d = tmp_path_factory.mktemp("conformance")
    return {n: write_generated(n, d) for n in GENERATED}


def _task(name, paths):
    return paths.get(name, name)


def _simulator_preset(task) -> str:
    """The non-nominal preset a simulator setting uses (the washout where there is one)."""
    others = [p for p in task.presets if p != task.nominal]
    return "washout" if "washout" in others else (others[0] if others else task.nominal)


def _duration(task) -> float:
    """Two whole periods of a periodic forcing (one run-in, one DFT window); 60 s otherwise
    (the paper's task settles: its slowest closed-loop mode, -0.24 /s, falls by e^-14)."""
    T = common_period(task)
    return 60.0 if T is None else 2 * T


def _config(name, paths, **kw) -> SimConfig:
    task = load_task(_task(name, paths))
    kw.setdefault("motion", task.nominal)
    return SimConfig(task=_task(name, paths), **kw)


# -- HQSF: simulated against analytic (item 3) --------------------------------------------
def _hqsf_error(cfg: SimConfig) -> tuple[list, np.ndarray]:
    """Per metric axis, Q = (U_sim - U) / sum_c |H_c C_c| (complex, on the compared frequencies) for the
    noise-free, cues-off run of ``cfg``; and the metric grid."""
    task = cfg.task_model()
    om = metric_grid(task)[0]
    res = jaxfid.simulate([cfg], np.arange(1))
    cmds = list(dict.fromkeys(a.command for a in task.metric_axes))
    core = network_for(cfg).cut(*cmds).core(delays="port", cues="off")
    H = core.freqresp(om, externals=cmds)  # (n_omega, signals, commands): the cut loop, delays exact
    C = {a.command: res.C[0, 0, i] for i, a in enumerate(task.metric_axes)}
    out = []
    for i, ax in enumerate(task.metric_axes):
        parts = [H[:, core.index(ax.numerator), j] * C[c] for j, c in enumerate(cmds)]
        U, size = sum(parts), sum(np.abs(p) for p in parts)  # size: |U| without the axes' cancellation
        use = size >= HQSF_MIN_LEVEL * size.max()
        out.append((ax.name, use, (res.U[0, 0, i] - U) / np.where(use, size, 1.0)))
    return out, om


@pytest.mark.parametrize("name", TASKS)
def test_simulated_hqsf_equals_the_analytic_one_to_first_order_in_dt(name, task_paths):
    task = load_task(_task(name, task_paths))
    # the washout preset where a task has one (a simulator setting), else the nominal (the
    # other presets of oh6a_hover leave a mode at -0.075 +- 1.95j /s, only e^-4.5 down after 60 s)
    motion = "washout" if "washout" in task.presets else task.nominal
    base = _config(name, task_paths, motion=motion, duration=_duration(task), cues=False, noise=False)
    (q1, om), (q2, _) = (_hqsf_error(dataclasses.replace(base, dt=dt)) for dt in (DT, DT2))
    for (ax, use, a), (_, use2, b) in zip(q1, q2):
        assert np.array_equal(use, use2) and use.sum() >= min(5, use.size)
        e1, d = np.abs(a[use]), np.abs(a[use] - b[use])
        bound = HQSF_RICHARDSON * d.max() + HQSF_FLOOR
        msg = f"{name} {ax}: max |Q(dt)| {e1.max():.3e} (at {om[use][e1.argmax()]:.3f} rad/s), bound {bound:.3e}"
        assert e1.max() <= bound, msg
        assert e1.max() <= HQSF_MAX, msg


def test_a_periodic_run_too_short_for_a_window_is_warned(task_paths):
    """One period of run (the old nieuwenhuizen study's 81.92 s) gives no whole-period
    window after a run-in: the DFTs then span the whole run, with a warning naming the
    duration that would give one (2 T - lead_in)."""
    cfg = _config("rate_plant", task_paths, duration=PERIOD, cues=False, noise=False)
    with pytest.warns(DFTWindowWarning, match=f"duration >= {2 * PERIOD - 0.6:g} s"):
        jaxfid.simulate([cfg], np.arange(1))


def test_the_windowed_dft_is_the_dft_of_the_records_over_the_window(task_paths):
    """The fast kernel's windowed DFT (the factored basis masked per DFT block) against
    numpy's sum_k x_k dt exp(-j w t_k) over the window's steps of its own records, on the
    cued generated task ``ks_washout`` with noise, two periods at dt = 10 ms: the window
    starts at step 2108, inside a hold period and inside a DFT block.  Tolerance 1e-12 of
    each signal's largest |DFT| (tests/test_kernel_reference.py's); and it differs from
    the whole run's DFT."""
    cfg = _config("ks_washout", task_paths, motion="washout", duration=2 * PERIOD, dt=0.01)
    res = jaxfid.simulate([cfg], np.arange(2), records=True)
    k0 = res.commands.dft_start
    assert k0 == cfg.steps - 2048 == 2108 and k0 % cfg.n_hold and k0 % 600
    t = np.asarray(res.commands.time)
    E = np.exp(-1j * np.outer(res.omega, t[k0:])) * cfg.dt
    for i, ax in enumerate(cfg.task_model().metric_axes):
        for D, sig in ((res.C, ax.command), (res.U, ax.numerator)):
            rec = np.asarray(res.records[sig][0])  # (seeds, steps)
            want = rec[:, k0:] @ E.T
            whole = rec @ (np.exp(-1j * np.outer(res.omega, t)) * cfg.dt).T
            scale = np.abs(want).max()
            assert np.abs(D[0, :, i] - want).max() <= 1e-12 * scale, sig
            assert np.abs(whole - want).max() > 1e-3 * scale, sig


def test_the_reference_kernel_sums_the_same_window():
    """The per-step reference (``jaxfid.kernel.reference``, each step's DFT term times the
    window) and the fast kernel agree with a window (``SharedInputs.dft_k0`` set by hand on
    the paper's layout, whose own forcing has none: the reference is written for it),
    starting at step 257 of configuration 1's 3 s, inside a period and a DFT block."""
    import jax
    import jax.numpy as jnp

    from jaxfid.config import METRIC_OMEGA
    from jaxfid.discrete import prepare
    from jaxfid.kernel import reference as R
    from jaxfid.kernel.rollout import kernel_static, rollout, seed_keys, shared_inputs

    cfg = table3_config("1", duration=3.0)
    prob = prepare([cfg])
    sys = jax.tree_util.tree_map(jnp.asarray, prob.system)
    inp = shared_inputs(prob.commands, cfg.dt, prob.layout.period)
    assert inp.dft_k0 is None  # the paper's task: the whole run
    inp = inp._replace(dft_k0=jnp.asarray(257, jnp.int32))
    keys = seed_keys(np.arange(2), prob.layout.hold_channels)[None]
    st = kernel_static(prob.layout, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip)
    fast, _ = rollout(st, sys, keys, inp)
    ref, _ = R.rollout_reference(st, sys, keys, inp)
    whole, _ = rollout(st, sys, keys, inp._replace(dft_k0=None))
    a, b, w = (np.asarray(r.dft) for r in (fast, ref, whole))
    scale = np.abs(b).max(axis=(0, 1, 3, 4), keepdims=True)
    assert np.all(scale > 0) and np.max(np.abs(a - b) / scale) < 1e-12
    assert np.max(np.abs(w - a) / scale) > 1e-3


# -- growth rate (item 1) ---------------------------------------------------------------------
def _continuous_dominant(cfg: SimConfig, lag: float = 0.0) -> complex:
    """The continuous closed loop's eigenvalue of largest real part (Pade delays, cues
    off), every delay element lengthened by ``lag`` s (zero delays too)."""
    from jaxfid.model.network import Delay, Network

    net = network_for(cfg)
    if lag:
        net = Network([dataclasses.replace(e, tau=e.tau + lag) if isinstance(e, Delay) else e for e in net.elements])
    ev = np.linalg.eigvals(net.core(delays="pade", cues="off", pade_order=PADE).A)
    return complex(ev[np.argmax(ev.real)])


@pytest.mark.parametrize("name", TASKS)
def test_growth_cues_off_is_the_continuous_loops_within_2_percent_at_the_nominal(name, task_paths):
    cfg = _config(name, task_paths, cues=False)
    g = linear_verdict(build_discrete(cfg))["growth_per_s"]
    lam = _continuous_dominant(cfg)
    assert abs(g - lam.real) <= 0.02 * abs(lam.real), (name, g, lam)


def _settings(name, paths) -> list:
    if name == "bo105_hover":  # the paper's configurations 9 and 11 (8% and 0.03 /s off at 5 ms)
        return [table3_config("9"), table3_config("11"), table3_config("7")]
    task = load_task(_task(name, paths))
    pre = _simulator_preset(task)
    return [_config(name, paths, motion=pre, del_m=0.05 if task.motion else 0.0, del_v=0.05)]


def growth_dt_bound(cfg: SimConfig) -> float:
    """The bound on |g(dt) - Re lambda| (1/s) at ``cfg.dt`` (``docs/model.md``, "Growth
    rate"): ``GROWTH_LAG_FACTOR`` |Re lambda(tau + dt/2) - Re lambda(tau)| + ``GROWTH_REL``
    dt |lambda|.  The discrete loop samples each signal that enters a delay element and
    holds it over a step (ZOH): to first order in dt a loop lags its continuous model by
    half a step for each sampled element it passes, delay lines compose exactly, and every
    loop passes at least one, so lengthening every delay element by dt/2 moves the
    dominant eigenvalue at least as far as the discretisation does (measured: 1.6-2.0x on
    Table 3's 7, 9, 11, 13, oh6a_hover, remnant_*, and the generated tasks); the second
    term covers the modes that no delay moves (a real washout or motion-path pole:
    measured <= 0.03 dt |lambda|)."""
    lam = _continuous_dominant(cfg)
    lag = _continuous_dominant(cfg, cfg.dt / 2)
    return GROWTH_LAG_FACTOR * abs(lag.real - lam.real) + GROWTH_REL * cfg.dt * abs(lam)


#: below this (relative to |lambda|, 1/s) the discrete growth equals the continuous one to
#: roundoff (mcruer_precision's dominant mode: 1e-15 and 1e-13 at the two dt) and the error
#: has no order to check
ROUNDOFF_GROWTH = 1e-9


@pytest.mark.parametrize("name", TASKS)
def test_growth_cues_off_within_the_dt_bound_at_two_dt(name, task_paths):
    """|g(dt) - Re lambda| <= growth_dt_bound at dt = 5 and 2.5 ms, on settings away from
    the nominal (delays 0.05 s, the washout; the paper's 7, 9 and 11), and the error is
    first order (halves with dt, to 10%)."""
    for cfg in _settings(name, task_paths):
        lam = _continuous_dominant(cfg)
        errs = []
        for dt in (DT, DT2):
            c = dataclasses.replace(cfg, dt=dt, cues=False)
            g = linear_verdict(build_discrete(c))["growth_per_s"]
            errs.append(abs(g - lam.real))
            assert errs[-1] <= growth_dt_bound(c), (name, cfg.name, dt, g, lam, growth_dt_bound(c))
        if errs[1] > ROUNDOFF_GROWTH * max(1.0, abs(lam)):  # a mode no delay or hold moves is exact to roundoff
            assert errs[0] / errs[1] == pytest.approx(2.0, rel=0.1), (name, cfg.name, errs)


def _iterated_growth(md, periods: int) -> float:
    """ln growth per second of the noise-free loop applied step by step as the rollout
    does (the sampling map at k mod N == 0, the other steps' map after it), from the
    slope of ln |z| over the second half of ``periods`` hold periods."""
    N = md.layout.period
    F = step_maps(md, False)[0]
    Fs = step_maps(md, True)[0] if md.layout.n_hold else F
    z = np.random.default_rng(1).standard_normal(F.shape[0])
    logn, acc = [], 0.0
    for _ in range(periods):
        for i in range(N):
            z = (Fs if i == 0 else F) @ z
        nz = np.linalg.norm(z)
        acc += np.log(nz)
        z /= nz
        logn.append(acc)
    y = np.asarray(logn[periods // 2:])
    t = np.arange(y.size) * N * md.cfg.dt
    return float(np.polyfit(t, y, 1)[0])


@pytest.mark.parametrize("name", TASKS)
def test_growth_cues_on_is_the_iterated_maps(name, task_paths):
    md = build_discrete(_config(name, task_paths))
    d = linear_verdict(md, method="dense")
    a = linear_verdict(md, method="iterative")
    assert d["period_steps"] == md.layout.period and d["period_s"] == pytest.approx(md.cfg.dt * md.layout.period)
    assert a["growth_per_s"] == pytest.approx(d["growth_per_s"], rel=1e-8)
    it = _iterated_growth(md, periods=int(400.0 / map_period(md)[1]))  # 400 s of steps
    assert abs(it - d["growth_per_s"]) <= 2e-3 + 0.02 * abs(d["growth_per_s"]), (name, it, d["growth_per_s"])
    if not md.layout.n_hold:  # no cue block: cues on changes nothing (the old 12x defect)
        off = linear_verdict(build_discrete(dataclasses.replace(md.cfg, cues=False)))
        assert d["growth_per_s"] == pytest.approx(off["growth_per_s"], rel=1e-8)


# -- the metric of the nominal against itself -----------------------------------------------
@pytest.mark.parametrize("name", TASKS)
def test_the_nominal_against_itself_has_metric_zero(name, task_paths):
    cfg = _config(name, task_paths, duration=12.0, dt=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 12 s: too short for the band and for a DFT window (warned)
        s, _ = jaxfid.evaluate(cfg, seeds=2)
    assert s.status == "stable"
    assert s.metric == 0.0
    for ax in cfg.task_model().metric_axes:
        assert getattr(s, f"metric_{ax.name}") == 0.0


# -- solved gains and loop margins ----------------------------------------------------------
def _nominal_net(task):
    from jaxfid.task.builder import build_network, solve_gains

    gains = solve_gains(task)
    return build_network(task, motion=task.nominal if task.motion else None, gains=gains), gains


@pytest.mark.parametrize("name", TASKS)
def test_solved_gains_meet_their_specifications(name, task_paths):
    from jaxfid.model.loop import loop_margins
    from jaxfid.task.builder import loop_gain_fn

    task = load_task(_task(name, task_paths))
    net, _ = _nominal_net(task)
    specs = [(lp, g) for lp in task.loops for g in lp.gains.values() if g.value is None]
    if not specs:
        pytest.skip(f"{name}: no solved gain")
    for lp, g in specs:
        m = loop_margins(loop_gain_fn(task, net, lp.name, single=True))  # the loop the solve uses
        if g.spec == "crossover":
            assert m["crossover_rad_s"] == pytest.approx(g.target, abs=1e-8), (name, lp.name, m)
        elif g.spec == "phase_margin":
            assert m["phase_margin_deg"] == pytest.approx(g.target, abs=1e-6), (name, lp.name, m)


def _pade_loop(task, net, loop: str, single: bool) -> control.StateSpace:
    """L(s) of ``loop`` as the report breaks it, with Pade delays (python-control)."""
    from jaxfid.task.builder import loop_break, loop_cut

    brk = loop_break(task, loop)
    cut = loop_cut(task, loop) if single else ()
    core = net.cut(*(cut + (brk,))).core(delays="pade", cues="off", pade_order=PADE)
    return -core.to_statespace(inputs=[brk], outputs=[brk + "__ret"])


@pytest.mark.parametrize("name", TASKS)
def test_loop_margins_equal_python_controls(name, task_paths):
    from jaxfid.task.report import loop_report, nested

    task = load_task(_task(name, task_paths))
    net, gains = _nominal_net(task)
    rep = loop_report(task, motions=[task.nominal], gains=gains)[task.nominal]
    for lp in task.loops:
        r = rep[lp.name]
        gm, pm, _, wpc, wgc, _ = (np.atleast_1d(np.asarray(v, float)) for v in
                                  control.stability_margins(_pade_loop(task, net, lp.name, nested(task, lp.name)),
                                                            returnall=True))
        where = f"{name} {lp.name}"
        if r["crossover_rad_s"] is None:
            assert wgc.size == 0 or not np.isfinite(wgc).any(), where
        else:
            i = int(np.nanargmin(wgc))
            assert wgc[i] == pytest.approx(r["crossover_rad_s"], rel=1e-6), where
            assert pm[i] == pytest.approx(r["phase_margin_deg"], abs=1e-3), where
        if r["gain_margin_db"] is not None:
            # w > 0: python-control 0.10.2 lists w = 0 as a phase crossing where L(0) is 0 (a
            # washout's zero: gm 7.7e12 on ks_washout's motion loop) or infinite (an integrator),
            # where the phase is undefined; the report's margin is the first real crossing
            above = [(w, g) for w, g in zip(wpc, gm) if np.isfinite(w) and w > 0 and
                     (r["crossover_rad_s"] is None or w > r["crossover_rad_s"])]
            w, g = min(above)
            assert 20 * np.log10(g) == pytest.approx(r["gain_margin_db"], abs=1e-3), where


# -- tests the mutation audit found missing (items 8, 9) --------------------------------------
def test_noise_keys_are_independent_across_channels():
    """noise_key(seed, channel) built as fold_in(seed + channel) would make seed s on
    channel c + 1 the key of seed s + 1 on channel c; the draws must differ (and seeds
    and channels both change the key: reference, distinctness of the draws)."""
    import jax

    from jaxfid.kernel.rollout import seed_keys
    from jaxfid.model.visual_cue import noise_key

    k = np.asarray(seed_keys(np.arange(4), np.arange(5)))  # (seed, channel, 2)
    flat = {tuple(x) for x in k.reshape(-1, 2)}
    assert len(flat) == 20  # every (seed, channel) its own key
    for s in range(3):
        for c in range(4):
            assert tuple(k[s, c + 1]) != tuple(k[s + 1, c]), (s, c)
            z1 = jax.random.normal(noise_key(s, c + 1), (64,))
            z2 = jax.random.normal(noise_key(s + 1, c), (64,))
            assert not np.allclose(z1, z2)


def test_the_verdict_at_exactly_half_the_seeds_diverged_is_stable():
    """SPEC 8: 'unstable' when most seeds diverge (> 50%): 8 of 16 is stable, 9 of 16 is
    not (the fractions as the simulated verdict computes them, from the per-seed flags)."""
    from types import SimpleNamespace

    from jaxfid.estimate.stability import combined_status, simulated_verdict

    cfg = SimpleNamespace(lead_in=0.6, steps=12120, dt=0.005, growth_start=15.0, growth_window=0.5, growth_rate=0.02)
    env = np.ones((16, 12))
    for n_bad, want in ((8, "stable"), (9, "unstable"), (7, "stable")):
        alive = np.ones(16, bool)
        alive[:n_bad] = False
        v = simulated_verdict(alive, env, cfg)
        assert v["unstable_fraction"] == n_bad / 16
        assert combined_status(True, v["unstable_fraction"]) == want, n_bad
    assert combined_status(True, 0.5) == "stable" and combined_status(True, 0.5 + 1 / 16) == "unstable"
    assert combined_status(False, 0.0) == "unstable"

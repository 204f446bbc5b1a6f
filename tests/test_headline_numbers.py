"""The headline numbers of Table 3 (SPEC 8-9; issue 15 item 2): every metric version, both
noise floors, the unstable fractions and the status recomputed with plain numpy from the
rollout's C, U, alive and env, and the paper's conclusions checked on one run.

One run serves every test here: Table 3 (the nominal and configurations 1-13 on seeds
0-31, the independent nominal ensemble on seeds 10**6 + 0..31), 60 s, float64.

The recomputation imports nothing from jaxfid's metric, HQSF or Table 3 code; it follows
SPEC 8 as written:

* per-record HQSF |U/C|; ensemble HQSF |sum_k w_k conj(C_k) U_k| / sum_k w_k |C_k|^2 over
  the kept seeds;
* Eq. 9: the mean over the two axes of the trapezoidal integral of |H - H_nom| over the
  integral of H_nom, 0.1-10 rad/s;
* ``metric``: the configuration's ensemble against the nominal on the same seeds;
  ``metric_mean``: the mean over seeds of the per-record metric, seed k against seed k of
  the independent nominal ensemble; its interval: the percentile bootstrap of that mean
  (2000 resamples, numpy's default_rng(0), the documented choice [R]);
* the noise floors: the same two computations for the nominal against the independent
  nominal ensemble;
* a seed is dropped (the diverged-seed mask) when it left the bound (``alive`` false) or
  its log envelope grew faster than ``growth_rate`` over the segments after
  ``growth_start`` in the last ``growth_window`` of the run (a least-squares line,
  ``np.polyfit``); the unstable fraction is the dropped fraction; status is unstable when
  the linear verdict is (taken from :func:`jaxfid.estimate.stability.linear_verdict`,
  which ``tests/test_rollout.py`` checks against the paper's pattern) or more than half
  of the seeds are dropped; an unstable configuration has no metric.
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxfid.config import PAPER_METRIC, TABLE3, table3_config
from jaxfid.estimate.stability import linear_verdict
from jaxfid.studies.engine import simulate

N_SEEDS = 32
DURATION = 60.0
NOMINAL_B_OFFSET = 10**6  # SPEC 8: the independent nominal ensemble's seeds start here
NAMES = list(TABLE3)
I_NOM, I_B = 0, len(NAMES)
BAND = (0.1, 10.0)  # SPEC 8 [R]
METRIC_KEYS = ("metric", "metric_roll", "metric_heave", "metric_mean", "metric_ci_low", "metric_ci_high")


def _summarize(result, indices, nominal_index, nominal_B_index, **kw):
    """The summary under test (``jaxfid.estimate.summary.summarize``), as (columns, HQSF) pairs."""
    from jaxfid.estimate.summary import summarize

    return [(s.row(), s.hqsf) for s in summarize(result, indices, nominal_index, nominal_B_index, **kw)]


@pytest.fixture(scope="module")
def run():
    cfgs = [table3_config(n) for n in NAMES] + [table3_config("nominal", name="nominal_B")]
    assert all(c.duration == DURATION for c in cfgs)
    seeds = np.arange(N_SEEDS)
    r = simulate(cfgs, [seeds] * len(NAMES) + [seeds + NOMINAL_B_OFFSET])
    linear = [linear_verdict(m) for m in r.models]
    return r, linear


@pytest.fixture(scope="module")
def summary(run):
    r, linear = run
    return [s for s, _ in _summarize(r, range(len(NAMES)), I_NOM, I_B, linear=linear)]


# -- the independent recomputation (plain numpy) ------------------------------------------
def _trapz(y, w):
    return np.sum(0.5 * (y[..., 1:] + y[..., :-1]) * np.diff(w), axis=-1)


def _eq9_axes(H, Hn, w):
    """Per-axis Eq. 9 ratio; H, Hn (..., 2, n_w) on the band's grid w."""
    return _trapz(np.abs(H - Hn), w) / _trapz(Hn, w)


def _h1(C, U, keep):
    k = keep.astype(float)[:, None, None]
    return np.abs(np.sum(k * np.conj(C) * U, axis=0)) / np.sum(k * np.abs(C) ** 2, axis=0)


def _per_record(C, U, keep, C_ref, U_ref, keep_ref, w, sel):
    m = _eq9_axes(np.abs(U[..., sel]) / np.abs(C[..., sel]), np.abs(U_ref[..., sel]) / np.abs(C_ref[..., sel]), w)
    return np.where(keep & keep_ref, m.mean(axis=-1), np.nan)


def _bootstrap(x, n_boot=2000, level=0.95, seed=0):
    x = x[np.isfinite(x)]
    idx = np.random.default_rng(seed).integers(0, x.size, size=(n_boot, x.size))
    return tuple(np.quantile(x[idx].mean(axis=1), [(1 - level) / 2, (1 + level) / 2]))


def _dropped(alive, env, cfg):
    """The diverged-seed mask: bound left or envelope growth (least squares, np.polyfit)."""
    t0, t1 = -cfg.lead_in, cfg.duration
    nseg = env.shape[-1]
    edges = np.linspace(t0, t1, nseg + 1)
    start = max(cfg.growth_start, t1 - cfg.growth_window * (t1 - t0))
    use = edges[:-1] >= start - 1e-9
    grows = np.zeros(alive.shape, bool)
    if use.sum() >= 3:
        x = 0.5 * (edges[:-1] + edges[1:])[use]
        slope = np.polyfit(x, np.log(np.maximum(env[:, use], 1e-300)).T, 1)[0]
        grows = slope > cfg.growth_rate
    return ~alive | grows


def recompute(r, linear, alive=None, env=None, *, nominal=I_NOM, nominal_B=I_B, boot_seed=0) -> list[dict]:
    """Every summary number of every configuration, from r.C, r.U, alive, env (numpy only).

    ``nominal``, ``nominal_B``, ``boot_seed``: the choices SPEC 8 makes, changeable to
    show that the comparison tells them apart."""
    I_NOM, I_B = nominal, nominal_B
    alive = r.alive if alive is None else alive
    env = r.env if env is None else env
    sel = (r.omega >= BAND[0] - 1e-9) & (r.omega <= BAND[1] + 1e-9)
    w = r.omega[sel]
    keep = [~_dropped(alive[i], env[i], r.configs[i]) for i in range(len(r.configs))]
    # the floors use the nominal and the independent nominal ensemble, each with its own mask
    floor = _eq9_axes(_h1(r.C[I_NOM], r.U[I_NOM], keep[I_NOM])[:, sel], _h1(r.C[I_B], r.U[I_B], keep[I_B])[:, sel], w)
    floor_pr = _per_record(r.C[I_NOM], r.U[I_NOM], keep[I_NOM], r.C[I_B], r.U[I_B], keep[I_B], w, sel)
    out = []
    for i, cfg in enumerate(r.configs[:len(NAMES)]):
        frac = float(np.mean(~keep[i]))
        stable = bool(linear[i]["stable"]) and frac <= 0.5
        row = {"status": "stable" if stable else "unstable", "unstable_fraction": frac,
               "linear_stable": bool(linear[i]["stable"]), "seeds": int(r.C.shape[1]),
               "noise_floor": float(floor.mean()), "noise_floor_mean": float(np.nanmean(floor_pr)),
               **{k: None for k in METRIC_KEYS}}
        if stable:
            ax = _eq9_axes(_h1(r.C[i], r.U[i], keep[i])[:, sel], _h1(r.C[I_NOM], r.U[I_NOM], keep[I_NOM])[:, sel], w)
            pr = _per_record(r.C[i], r.U[i], keep[i], r.C[I_B], r.U[I_B], keep[I_B], w, sel)
            lo, hi = _bootstrap(pr, seed=boot_seed)
            row.update(metric=float(ax.mean()), metric_roll=float(ax[0]), metric_heave=float(ax[1]),
                       metric_mean=float(np.nanmean(pr)), metric_ci_low=float(lo), metric_ci_high=float(hi))
            row["_pr"] = pr
        out.append(row)
    return out


def _compare(got, ref, names=NAMES):
    for n, g, e in zip(names, got, ref):
        for k, v in e.items():
            if k.startswith("_"):
                continue
            if v is None or isinstance(v, (str, bool, int)):
                assert g[k] == v, (n, k, g[k], v)
            else:
                assert g[k] == pytest.approx(v, rel=1e-12, abs=1e-15), (n, k, g[k], v)


# -- tests ----------------------------------------------------------------------------------
def test_every_headline_number_recomputed_with_numpy(run, summary):
    """``metric``, its per-axis values, ``metric_mean`` and its bootstrap interval, both
    noise floors, the unstable fractions, the linear verdicts and the status of every Table
    3 configuration equal the plain-numpy recomputation of the module docstring to 1e-12
    (reference: SPEC 8 re-implemented from r.C, r.U, r.alive, r.env; 32 seeds, 60 s).  The
    bootstrap interval also agrees with the normal-theory interval mean +- 1.96 sd/sqrt(n)
    (half-widths within 20%: an independent check of the resampling itself)."""
    r, linear = run
    ref = recompute(r, linear)
    _compare(summary, ref)
    for n, e in zip(NAMES, ref):
        if e["metric_mean"] is None:
            continue
        pr = e["_pr"][np.isfinite(e["_pr"])]
        half = 1.96 * pr.std(ddof=1) / np.sqrt(pr.size)
        assert e["metric_ci_low"] < e["metric_mean"] < e["metric_ci_high"], n
        assert (e["metric_ci_high"] - e["metric_ci_low"]) / 2 == pytest.approx(half, rel=0.2), n


def test_recomputation_tells_the_choices_apart(run, summary):
    """The comparison above can fail: recomputed with the two nominal ensembles swapped
    (``metric`` against the independent ensemble, ``metric_mean`` seed k against the
    nominal's own seed k) or with another bootstrap seed, configuration 1's numbers move by
    far more than its 1e-12 tolerance (reference: the summary)."""
    r, linear = run
    got = summary[1]
    swapped = recompute(r, linear, nominal=I_B, nominal_B=I_NOM)[1]
    other_boot = recompute(r, linear, boot_seed=1)[1]
    for k in ("metric", "metric_roll", "metric_heave", "metric_mean", "noise_floor"):
        assert abs(swapped[k] - got[k]) > 1e-4, k
    assert abs(other_boot["metric_ci_low"] - got["metric_ci_low"]) > 1e-5
    assert other_boot["metric_mean"] == pytest.approx(got["metric_mean"], rel=1e-12)


def test_diverged_seeds_are_masked_everywhere(run):
    """With seeds marked diverged -- two seeds of configuration 1 and one of the nominal and
    of the independent nominal ensemble that left the bound, one seed of configuration 2
    whose log envelope is given an extra 0.3 /s slope over the run's second half (net
    about +0.15 /s: it decays at about -0.15 /s after the maneuver; only the growth test
    flags it) -- the summary still equals the numpy recomputation (which nominal ensemble feeds
    which version, which seeds each drops), and the mask matters: the same numbers with
    every seed kept differ (by more than 1e-6)."""
    r, linear = run
    alive, env = r.alive.copy(), r.env.copy()
    alive[1, [3, 7]] = False
    alive[I_NOM, 5] = False
    alive[I_B, 2] = False
    nseg = env.shape[-1]
    t = np.linspace(-0.6, DURATION, nseg + 1)[:-1]
    env[2, 4] *= np.exp(0.3 * np.clip(t - 30.0, 0.0, None))
    r2 = r._replace(alive=alive, env=env)
    got = [s for s, _ in _summarize(r2, range(len(NAMES)), I_NOM, I_B, linear=linear)]
    ref = recompute(r, linear, alive=alive, env=env)
    _compare(got, ref)
    assert ref[1]["unstable_fraction"] == 2 / N_SEEDS and ref[2]["unstable_fraction"] == 1 / N_SEEDS
    unmasked = recompute(r, linear)
    for i in (0, 1, 2):
        for k in ("metric", "metric_mean", "noise_floor", "noise_floor_mean"):
            if ref[i][k] is not None and ref[i][k] != 0.0:
                assert abs(ref[i][k] - unmasked[i][k]) > 1e-6, (NAMES[i], k)


def test_small_motion_worse_than_large_by_three_noise_floors(summary):
    """The paper's first conclusion (Table 3: 0.47 vs 0.21, 0.53 vs 0.28, 0.47 vs 0.30):
    for each pair 1/2, 3/4, 5/6 (large / small motion, same visual cues) small motion's
    ``metric`` exceeds large motion's by more than three noise floors (the nominal against
    an independent nominal ensemble, the scatter of ``metric`` itself), 32 seeds, 60 s.
    Measured: floor 0.047, differences 4.2, 3.7 and 3.6 floors (0.20, 0.17, 0.17)."""
    m = {n: s for n, s in zip(NAMES, summary)}
    floor = m["nominal"]["noise_floor"]
    assert 0 < floor < 0.1
    for large, small in (("1", "2"), ("3", "4"), ("5", "6")):
        assert m[small]["metric"] - m[large]["metric"] > 3 * floor, (large, small, m[large]["metric"],
                                                                       m[small]["metric"], floor)


def test_table3_status_pattern_on_60s_runs(summary):
    """Table 3's status column (reference: the paper; SPEC 9): 9, 11 and 13 unstable, every
    other configuration stable, on 60 s runs with 32 seeds.  Both verdicts behind it:
    the linear one says the same; on the simulated side no seed of a stable configuration
    diverges, 11 and 13 lose more than half of their seeds, and 9 (growing at about
    +0.02 /s, SPEC 8) at least one but not most -- the case the combined status exists for.
    Stable configurations have every metric cell, unstable ones none."""
    for n, s in zip(NAMES, summary):
        paper_unstable = PAPER_METRIC[n] is None
        assert s["status"] == ("unstable" if paper_unstable else "stable"), (n, s["status"])
        assert s["linear_stable"] == (not paper_unstable), n
        if not paper_unstable:
            assert s["unstable_fraction"] == 0.0, n
            assert all(s[k] is not None and np.isfinite(s[k]) for k in METRIC_KEYS), n
        else:
            assert all(s[k] is None for k in METRIC_KEYS), n
    f = {n: s["unstable_fraction"] for n, s in zip(NAMES, summary)}
    assert f["11"] > 0.5 and f["13"] > 0.5, f
    assert 0.0 < f["9"] <= 0.5, f


def test_status_pattern_needs_both_verdicts(run, summary):
    """The pattern test above can fail: with the growth test switched off (growth_rate
    1e9 /s) no seed of configuration 9 counts as diverged within 60 s, and with the linear
    verdict ignored (every configuration called linearly stable) 9 comes out stable, its
    simulated fraction being below one half (reference: the same run's summary)."""
    r, linear = run
    from dataclasses import replace

    no_growth = r._replace(configs=[replace(c, growth_rate=1e9) for c in r.configs])
    s9 = _summarize(no_growth, [NAMES.index("9")], I_NOM, I_B, linear=linear)[0][0]
    assert s9["unstable_fraction"] == 0.0
    all_stable = [dict(v, stable=True) for v in linear]
    s9 = _summarize(r, [NAMES.index("9")], I_NOM, I_B, linear=all_stable)[0][0]
    assert s9["status"] == "stable" and s9["unstable_fraction"] == summary[NAMES.index("9")]["unstable_fraction"]

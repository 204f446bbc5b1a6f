"""The streamed Welch spectra and ``metric_paper`` (issue 13) against scipy and by hand."""

import numpy as np
import pytest
import scipy.signal

from jaxfid.config import WelchOptions, table3_config, validate_pairing
from jaxfid.estimate.metric import bootstrap_ci
from jaxfid.estimate.paper_metric import PAPER_KEYS, metric_paper, metric_paper_from_result
from jaxfid.kernel import sharding
from jaxfid.studies.engine import PLATFORM_FIELDS, REDUCTION_FIELDS, WELCH_FIELDS, execute, Chunk, simulate

AXES = (("phi_c", "u_m_roll"), ("hdot_c", "u_m_heave"))


def _scipy_spectra(r, cfg, seg, win):
    """scipy.signal.csd / welch of the recorded c, u_m from t = 0 on: (cfg, seeds, 2, bins)."""
    t = r.records["time"]
    i0 = int(np.argmin(np.abs(t)))
    assert abs(t[i0]) < 1e-12
    M = int(round(seg / cfg.dt))
    kw = dict(fs=1 / cfg.dt, window=win, nperseg=M, noverlap=M // 2, detrend="constant", scaling="density", axis=-1)
    nb = r.welch_omega.size
    cu, cc = [], []
    for c, u in AXES:
        f, p = scipy.signal.csd(r.records[c][..., i0:], r.records[u][..., i0:], **kw)
        _, q = scipy.signal.welch(r.records[c][..., i0:], **kw)
        np.testing.assert_allclose(2 * np.pi * f[1:nb + 1], r.welch_omega, rtol=1e-12)
        cu.append(p[..., 1:nb + 1])
        cc.append(q[..., 1:nb + 1])
    return np.stack(cu, axis=-2), np.stack(cc, axis=-2)


@pytest.fixture(scope="module")
def pair_run():
    """Configuration 1 and a diverging one (del_v = 0.3 s), 5 seeds, 25 s, records and Welch
    (7.5 s Hann: its 3.75 s hop is longer than a DFT block)."""
    cfgs = [table3_config("1", duration=25.0), table3_config("1", del_v=0.3, name="diverging", duration=25.0)]
    return cfgs, simulate(cfgs, np.arange(5), records=True, welch=WelchOptions(7.5, "hann"))


def test_streamed_welch_equals_scipy(pair_run):
    """The Welch spectra streamed in the scan equal scipy.signal.csd / scipy.signal.welch
    (periodic Hann, nperseg, noverlap = nperseg // 2, detrend='constant', density scaling)
    of the recorded phi_c, hdot_c, u_m of the same run from t = 0 on, to 1e-9 relative, on
    the bins k = 1 .. the first bin at or above 10 rad/s."""
    cfgs, r = pair_run
    assert r.welch_omega[0] == pytest.approx(2 * np.pi / 7.5) and r.welch_omega[-1] >= 10.0 > r.welch_omega[-2]
    cu, cc = _scipy_spectra(r, cfgs[0], 7.5, "hann")
    for got, ref in ((r.welch_cu[0], cu[0]), (r.welch_cc[0], cc[0])):
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("seg,win,dur", [(5.0, "boxcar", 16.0), (2.0, "hann", 16.0), (8.4, "hann", 29.4)])
def test_streamed_welch_equals_scipy_short_segments_and_tiles(seg, win, dur, monkeypatch):
    """As above for a rectangular window, for segments whose hop (2.5 s, 1 s) is shorter
    than a DFT block (several boundaries in a block), and for a last segment that ends on the
    run's very last step (29.4 s = exactly 10 DFT blocks), run in tiles of 4 seeds (several
    tiles): scipy.signal.csd / welch of the records, 1e-9 relative."""
    monkeypatch.setattr(sharding, "CPU_TILE", 4)
    cfg = table3_config("3", duration=dur)
    r = simulate([cfg], np.arange(8), records=True, welch=WelchOptions(seg, win))
    cu, cc = _scipy_spectra(r, cfg, seg, win)
    for got, ref in ((r.welch_cu, cu), (r.welch_cc, cc)):
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("tile", [None, 4])
def test_existing_reductions_bit_identical_with_welch_on_and_off(pair_run, tile, monkeypatch):
    """Every existing reduction (DFTs, errors, peaks, envelope, alive, divergence step) is
    bit-identical with the Welch spectra on (two settings) and off, all seeds at once and in
    tiles of 4 seeds; without them the chunk arrays hold no Welch field."""
    if tile:
        monkeypatch.setattr(sharding, "CPU_TILE", tile)
    cfgs, _ = pair_run
    got = {}
    for w in (None, WelchOptions(7.5), WelchOptions(2.0, "boxcar")):
        out = []
        execute([Chunk(tuple(cfgs), np.stack([np.arange(8)] * 2))], welch=w, done=lambda ch, a, p: out.append(a))
        got[w] = out[0]
    off = got.pop(None)
    assert not any(f in off for f in WELCH_FIELDS)
    for on in got.values():
        assert all(f in on for f in WELCH_FIELDS)
        assert not any(f in on or f in off for f in PLATFORM_FIELDS)  # opt-in, off here
        for f in REDUCTION_FIELDS:
            if f not in WELCH_FIELDS + PLATFORM_FIELDS:
                assert off[f].dtype == on[f].dtype and np.array_equal(off[f], on[f]), f


def test_diverged_seeds_have_zero_spectra_and_are_excluded(pair_run):
    """A diverging configuration's records get zero Welch spectra (as their DFTs) and no NaN;
    metric_paper excludes them and counts only the seeds alive in both runs."""
    cfgs, r = pair_run
    dead = ~r.alive[1]
    assert r.alive[0].all() and 0 < dead.sum() < 5
    assert np.all(r.welch_cu[1, dead] == 0) and np.all(r.welch_cc[1, dead] == 0)
    assert np.all(r.welch_cc[1, ~dead] > 0)
    assert np.all(np.isfinite(r.welch_cu)) and np.all(np.isfinite(r.welch_cc))
    m = metric_paper_from_result(r, 1, 0, 0)
    assert m["metric_paper_seeds"] == (~dead).sum() and np.isfinite(m["metric_paper"])
    m = metric_paper_from_result(r, 1, 0, 0, alive=np.zeros(5, bool))
    assert m["metric_paper_seeds"] == 0 and m["metric_paper"] is None
    part = r.alive[0].copy()
    part[[1, 3]] = False
    m = metric_paper_from_result(r, 0, 0, 0, alive=part)
    assert m["metric_paper_seeds"] == 3


def _by_hand(cu, cc, cu_ref, cc_ref, wom, omega, band):
    """Eq. 9 per record written out: np.interp per axis, np.trapezoid over the band."""
    out = []
    for k in range(cu.shape[0]):
        vals = []
        for a in range(2):
            h = np.interp(omega, wom, np.abs(cu[k, a]) / cc[k, a])
            hr = np.interp(omega, wom, np.abs(cu_ref[k, a]) / cc_ref[k, a])
            m = (omega >= band[0] - 1e-9) & (omega <= band[1] + 1e-9)
            vals.append(np.trapezoid(np.abs(h - hr)[m], omega[m]) / np.trapezoid(hr[m], omega[m]))
        out.append(np.mean(vals))
    return np.array(out)


def test_metric_paper_by_hand_from_scipy_spectra():
    """metric_paper from the streamed spectra equals the estimator written out by hand on
    scipy's spectra of the records (np.interp, np.trapezoid, np.median, np.percentile) for
    both pairings; the paired nominal against itself is exactly 0; the floor is the
    nominal against the independent ensemble."""
    cfgs = [table3_config("nominal", duration=20.0), table3_config("4", duration=20.0),
            table3_config("nominal", duration=20.0, name="nominal_B")]
    seeds = [np.arange(6), np.arange(6), np.arange(6) + 10**6]
    r = simulate(cfgs, seeds, records=True, welch=True)
    cu, cc = _scipy_spectra(r, cfgs[0], 10.0, "hann")
    om, band = r.omega, (0.1, 10.0)
    for pairing, ref in (("paired", 0), ("independent", 2)):
        m = metric_paper_from_result(r, 1, 0, 2, pairing=pairing)
        assert tuple(m) == PAPER_KEYS
        v = _by_hand(cu[1], cc[1], cu[ref], cc[ref], r.welch_omega, om, band)
        assert m["metric_paper"] == pytest.approx(np.median(v), rel=1e-9)
        assert m["metric_paper_p05"] == pytest.approx(np.percentile(v, 5), rel=1e-9)
        assert m["metric_paper_p95"] == pytest.approx(np.percentile(v, 95), rel=1e-9)
        # 6 seeds: fewer than MIN_SEEDS_FOR_INTERVAL, so no interval (test_bootstrap_median_interval checks one)
        assert m["metric_paper_ci_low"] is None and m["metric_paper_ci_high"] is None
        assert m["metric_paper_seeds"] == 6
        floor = _by_hand(cu[0], cc[0], cu[2], cc[2], r.welch_omega, om, band)
        assert m["metric_paper_floor"] == pytest.approx(np.median(floor), rel=1e-9)
    assert metric_paper_from_result(r, 0, 0, 2)["metric_paper"] == 0.0


def test_bootstrap_median_interval():
    """bootstrap_ci(statistic=np.median) is the percentile interval of resampled medians
    (checked against a direct loop with the same generator) and the default stays the mean."""
    x = np.random.default_rng(3).lognormal(size=41)
    lo, hi = bootstrap_ci(x, statistic=np.median, n_boot=500, seed=7)
    rng = np.random.default_rng(7)
    idx = rng.integers(0, x.size, size=(500, x.size))
    meds = np.array([np.median(x[i]) for i in idx])
    assert (lo, hi) == (pytest.approx(np.quantile(meds, 0.025)), pytest.approx(np.quantile(meds, 0.975)))
    assert lo < np.median(x) < hi
    assert bootstrap_ci(x, n_boot=500, seed=7) != (lo, hi)


@pytest.mark.parametrize("kw,dur,msg", [
    (dict(segment=0.5), 60.0, "shorter than 1 s"),
    (dict(segment=70.0), 60.0, "longer than the record"),
    (dict(segment=10.0025), 60.0, "not a whole number of steps"),
    (dict(segment=10.005), 60.0, "even number of steps"),
    (dict(segment=10.0), 12.0, "needs at least 2"),
    (dict(window="hamming"), 60.0, "window must be one of"),
])
def test_bad_welch_options_are_refused_by_name(kw, dur, msg):
    """Bad welch_segment / window: an error naming the option and the allowed range,
    never a NaN."""
    with pytest.raises(ValueError, match=msg):
        WelchOptions(**kw).steps(0.005, dur)
    if "window" not in kw:
        with pytest.raises(ValueError, match="welch_segment"):
            WelchOptions(**kw).steps(0.005, dur)


def test_bad_pairing_and_short_run_are_refused():
    """An unknown pairing is refused by name; a run too short for two segments says so
    before anything is simulated."""
    with pytest.raises(ValueError, match="pairing must be one of"):
        validate_pairing("crossed")
    z = np.zeros((2, 2, 3))
    a = np.ones(2, bool)
    with pytest.raises(ValueError, match="pairing"):
        metric_paper(z, z, a, z, z, a, z, z, a, np.arange(1.0, 4.0), pairing="both")
    with pytest.raises(ValueError, match="at least 2"):
        simulate([table3_config("1", duration=12.0)], [0], welch=True)

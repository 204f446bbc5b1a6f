"""The visual cue model's noise spectrum (SPEC 6; issue 15 item 7): tightened until the
hold's sinc^2 or a 10% error in w_f fails it."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from jaxfid.model import visual_cue as vc

DT, TS, DVAR = 0.005, 0.06, 0.5
N_HOLD = int(round(TS / DT))
#: sub-bands (rad/s) whose mean PSD ratio is checked; from 1 rad/s (the first Welch bins
#: lose power to the segment-mean detrend) to 80 rad/s (below the hold's null at 2 pi/ts =
#: 105 rad/s, where Hann leakage dominates)
BANDS = ((1, 5), (5, 10), (10, 20), (20, 40), (40, 60), (60, 80))
TOL = 0.03


def _theory(w, w_f=vc.W_F, hold=True):
    """One-sided PSD per rad/s of n for x = 1, in discrete time exactly: the held sequence
    (i.i.d. values of variance dvar over N = ts/dt steps) has the time-averaged spectrum
    dvar sin^2(N th/2) / (N sin^2(th/2)) (th = w dt, the Dirichlet kernel; N sinc^2(w ts/2)
    in the continuous limit), and the ZOH-exact F has |F|^2 = (1-a)^2 / |1 - a e^{-j th}|^2,
    a = exp(-w_f dt); one-sided per rad/s is 2 dt / (2 pi) times the two-sided density."""
    th = w * DT
    a = np.exp(-w_f * DT)
    F2 = (1 - a) ** 2 / (1 - 2 * a * np.cos(th) + a * a)
    with np.errstate(invalid="ignore", divide="ignore"):  # w = 0: not used
        D = np.sin(N_HOLD * th / 2) ** 2 / (N_HOLD * np.sin(th / 2) ** 2) if hold else np.full_like(th, N_HOLD)
    return 2 * DT * DVAR * F2 * D / (2 * np.pi)


def _band_ratios(w, P, theory):
    return np.array([np.mean(P[(w > lo) & (w < hi)] / theory[(w > lo) & (w < hi)]) for lo, hi in BANDS])


def _measured():
    p = vc.CueParams(jnp.array(DVAR), jnp.array(vc.W_F), DT, N_HOLD)
    x = jnp.ones(2**14)
    run = jax.jit(jax.vmap(lambda k: vc.run(p, k, x)[1]))
    n = np.asarray(run(jax.vmap(lambda s: vc.noise_key(s, 0))(jnp.arange(256))))
    f, P = scipy.signal.welch(n, fs=1 / DT, nperseg=2048, axis=-1)
    return 2 * np.pi * f, P.mean(axis=0) / (2 * np.pi)  # per rad/s


def test_filtered_noise_spectrum_matches_F():
    """The cue noise on a constant displayed signal is F applied to the held multiplier
    sequence: its one-sided PSD (scipy.signal.welch, 256 seeds x 82 s, Hann segments of
    2048 steps) matches the exact discrete-time spectrum of :func:`_theory` within 3% in
    each sub-band mean of 1-80 rad/s (measured: within 1.4%; the band means' statistical
    scatter is about 1%).  The check can fail (each variant must miss by more than 6%):
    without the hold's Dirichlet / sinc^2 factor the comparison is off by 6.4% in 10-20
    rad/s and by 82% in 60-80, with w_f = 11 instead of 10 by 5.8% in 5-10 and 11.5% in
    10-20, and even with w_f = 10.5 by 6.0% in 10-20 and 10% in 40-60 rad/s.  The
    continuous formula of SPEC 6 (|F(jw)|^2 2 dvar ts sinc^2(w ts/2) / (2 pi)) agrees with
    the discrete one within 3% below 80 rad/s (measured 2.6%)."""
    w, P = _measured()
    ok = _band_ratios(w, P, _theory(w))
    assert np.all(np.abs(ok - 1) < TOL), ok
    for broken in (_theory(w, hold=False), _theory(w, w_f=11.0), _theory(w, w_f=10.5)):
        assert np.abs(_band_ratios(w, P, broken) - 1).max() > 2 * TOL
    band = (w > BANDS[0][0]) & (w < BANDS[-1][1])
    cont = vc.W_F**2 / (w**2 + vc.W_F**2) * 2 * DVAR * TS * np.sinc(w * TS / (2 * np.pi)) ** 2 / (2 * np.pi)
    assert np.max(np.abs(cont[band] / _theory(w)[band] - 1)) < 0.03

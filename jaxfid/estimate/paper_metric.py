"""The paper's own estimator: ``metric_paper`` (issue 13; SPEC 8) [R].

The paper does not say how its jagged single-record HQSFs (Figs. 15-16) were estimated.
This module reconstructs it:

* per record, HQSF_k(w) = |P_cu(w)| / P_cc(w) from segment-averaged (Welch) cross and auto
  spectra of the inner-loop command c (phi_c, hdot_c) and u_m of each axis, streamed in the
  scan (:class:`jaxfid.kernel.rollout.WelchSpec`: scipy's periodic Hann window, segments of
  ``welch_segment`` = 10 s [R], 50% overlap, segment mean removed, the record after t = 0),
  interpolated linearly onto the metric grid (below the first bin: that bin's value);
* Eq. 9 (:func:`jaxfid.estimate.metric.fidelity_metric`) of record k against the nominal's
  record on the *same seed* k (``pairing='paired'`` [R]: a simulation tool's fixed default
  noise seed gives the nominal and each configuration the same noise sequence) or against
  seed k of the independent nominal ensemble (``pairing='independent'``);
* reported as the median over seeds, the 5th and 95th percentiles of the per-seed values
  (the paper's number is one draw from that distribution), a bootstrap 95% interval of the
  median, the number of seeds used (seeds diverged in either run are excluded) and the
  floor: the same estimator for the nominal against the independent nominal ensemble.

When it is valid (issue 23 item 2; ``docs/model.md``, "When metric_paper is valid"):
:func:`command_share` is the share of a command's in-band energy that the estimator's
windowed segments capture -- Welch's estimate of the command's auto-spectrum, integrated
over the metric band on the metric grid, over the same estimate had the command's energy
been spread evenly over the record (its mean over every circular shift of the record: a
stationary command of the same spectrum scores 1).  :func:`metric_paper_validity` applies
it to each metric axis' noise-free command (:func:`jaxfid.estimate.hqsf.analytic_command`)
of a configuration and of its nominal; ``metric_paper`` is withheld where the smallest
share is below ``MIN_COMMAND_SHARE`` = 0.5 [R] unless asked for (``force_metric_paper``).

References
----------
Hess & Siwakosit (2001), Eqs. 8-9, Table 3, Figs. 15-16; Welch (1967).
"""

from __future__ import annotations

import functools

import numpy as np

from ..config import BAND, METRIC_OMEGA, validate_pairing
from .metric import bootstrap_ci, fidelity_metric

__all__ = ["PAPER_KEYS", "MIN_COMMAND_SHARE", "command_share", "command_shares", "metric_paper_validity", "welch_hqsf", "interp_matrix", "per_seed_paper_metric", "metric_paper",
           "metric_paper_from_result", "paper_floor", "paper_floor_from_result"]

#: the keys of :func:`metric_paper`, in table3.csv column order
PAPER_KEYS = ("metric_paper", "metric_paper_p05", "metric_paper_p95", "metric_paper_ci_low", "metric_paper_ci_high",
              "metric_paper_seeds", "metric_paper_floor")


#: [R] smallest share of a command's in-band energy the estimator's segments must capture
#: (:func:`command_share`) for ``metric_paper`` to be reported.  Derivation: the estimator
#: weighs a command's energy at time t by its windows' summed squares, g(t) =
#: sum_j w_j(t)^2 normalised to a mean of 1 over the record; the cue noise it divides out
#: is stationary (weighted by 1), so a share s raises the noise-to-command ratio of every
#: Welch spectrum by 1/s against a stationary forcing of the same energy.  0.5 allows at
#: most a doubling (3 dB).  With Hann windows at 50% overlap g(t) never falls below 0.73
#: (2/3 on long records) inside the record where two segments overlap, so any command
#: there passes; a share below 0.5 needs the energy where a single window tapers, its
#: first or last ~2.8 s for 10 s segments on 60 s (w(t)^2 < 0.5 x 0.6875), e.g. a pulse
#: at t = 1 s (g = 0.013).  The paper's task: 0.93 (roll), 0.78 (heave) on its nominal.
MIN_COMMAND_SHARE = 0.5

_UNSET = object()  # floor not given: computed


@functools.lru_cache(maxsize=8)
def _segment_weights(M: int, window: str, n_bins: int) -> np.ndarray:
    """V (n_bins, M), row k-1 the segment weights whose inner product with a segment is its
    windowed, mean-removed DFT at bin k (``detrend='constant'``, then the window)."""
    from scipy.signal import get_window

    w = get_window(window, M)  # scipy's periodic windows, as the kernel's
    E = np.exp(-2j * np.pi * np.outer(np.arange(1, n_bins + 1), np.arange(M)) / M)
    V = w * E
    V = V - V.sum(axis=1, keepdims=True) / M  # sum_n w_n e_n (x_n - mean x) = sum_n x_n (w_n e_n - W_k / M)
    V.flags.writeable = False
    return V


def _shift_average(V: np.ndarray, C2: np.ndarray) -> np.ndarray:
    """``Q_k N^2 = sum_m A2_km C2_m`` with A2_km = |sum_n V_kn exp(+j 2 pi m n / N)|^2 on a
    record of N = C2.size, one bin at a time (the host memory stays O(N), not O(n_bins N):
    the run-length part of a summary's memory is what the estimate counts)."""
    N = C2.size
    return np.array([np.abs(N * np.fft.ifft(v, n=N)) ** 2 @ C2 for v in V])


def command_share(c, dt: float, segment: int, noverlap: int, n_bins: int, *, window: str = "hann",
                  omega=METRIC_OMEGA, band=BAND) -> float:
    """Share of the in-band energy of a command ``c`` (the record after t = 0, samples
    ``dt`` apart) that ``metric_paper``'s Welch segments capture (``MIN_COMMAND_SHARE``).

    ``P(w_k)``: the estimator's auto-spectrum of ``c`` at its bins w_k = 2 pi k / (segment
    dt), k = 1 .. n_bins (segments of ``segment`` steps overlapping by ``noverlap``, each
    mean-removed and windowed, averaged); ``Q(w_k)``: the mean of the same over every
    circular shift of ``c`` (the command's energy spread evenly over the record), from the
    record's DFT, ``Q_k = sum_m |C_m|^2 |V_k(m)|^2 / N^2``.  Both are interpolated onto
    ``omega`` as the estimator interpolates its HQSF (:func:`interp_matrix`) and integrated
    over ``band`` (trapezoidal): the share is int P / int Q.  A stationary command scores 1
    in expectation; a command concentrated under one window's centre up to ~1.45 (Hann);
    one where every window tapers to 0.

    >>> x = np.random.default_rng(0).standard_normal(12000)
    >>> round(command_share(x, 0.005, 2000, 1000, 17), 1)
    1.1
    """
    c = np.asarray(c, float)
    N, M, hop = c.size, int(segment), int(segment) - int(noverlap)
    if not (0 < hop <= M <= N):
        raise ValueError(f"command_share: need 0 <= noverlap < segment <= record ({noverlap}, {segment}, {N} steps)")
    K = (N - M) // hop + 1
    V = _segment_weights(M, window, int(n_bins))
    segs = np.lib.stride_tricks.sliding_window_view(c, M)[::hop][:K]
    P = np.mean(np.abs(segs @ V.T) ** 2, axis=0)
    Q = _shift_average(V, np.abs(np.fft.fft(c)) ** 2) / N ** 2
    om = np.asarray(omega, float)
    I = interp_matrix(2 * np.pi * np.arange(1, n_bins + 1) / (M * dt), om)
    m = (om >= band[0] - 1e-9) & (om <= band[1] + 1e-9)
    q = np.trapezoid((I @ Q)[m], om[m])
    return float(np.trapezoid((I @ P)[m], om[m]) / q) if q > 0 else float("nan")


def command_shares(cfg, welch, *, band=None, omega=None) -> dict:
    """``{axis: command_share}`` of each metric axis' noise-free command of ``cfg``
    (:func:`jaxfid.estimate.hqsf.analytic_command`) under the Welch options ``welch``
    (:class:`jaxfid.config.WelchOptions`), on the task's metric grid unless ``band`` /
    ``omega`` are given."""
    from ..kernel.rollout import welch_spec
    from .hqsf import analytic_command
    from .metric import metric_grid

    om0, bd0 = metric_grid(cfg.task_model())
    om = om0 if omega is None else np.asarray(omega, float)
    bd = bd0 if band is None else tuple(band)
    M, nov, _ = welch.steps(cfg.dt, cfg.duration)
    sp = welch_spec(M, nov, welch.window, start=0, steps=int(round(cfg.duration / cfg.dt)), dt=cfg.dt, top=float(bd[1]))
    return {a: command_share(x, cfg.dt, M, nov, sp.n_bins, window=welch.window, omega=om, band=bd)
            for a, x in analytic_command(cfg).items()}


def metric_paper_validity(cfg, welch, *, nominal=None, band=None, omega=None, nominal_shares: dict | None = None) -> dict:
    """Whether ``metric_paper`` is valid for configuration ``cfg`` (and its ``nominal``,
    whose records it is compared with): each metric axis' :func:`command_share` of the
    noise-free command (:func:`jaxfid.estimate.hqsf.analytic_command`) under the Welch
    options ``welch`` (:class:`jaxfid.config.WelchOptions`).  ``nominal_shares``: the
    nominal's :func:`command_shares`, when already computed (a study's configurations share
    one nominal).

    Returns ``{'share': the smallest over the averaged axes of cfg and nominal,
    'share_by_axis': {axis: cfg's}, 'nominal_share_by_axis': {...}, 'min_share':
    MIN_COMMAND_SHARE, 'valid': bool, 'reason': None or one line}``."""
    from .metric import metric_grid

    task = cfg.task_model()
    om0, bd0 = metric_grid(task)  # the configuration's grid for both (its nominal flies the same task)
    omega = om0 if omega is None else omega
    band = bd0 if band is None else band
    out = {"min_share": MIN_COMMAND_SHARE}
    worst = None
    for key, c in (("share_by_axis", cfg), ("nominal_share_by_axis", nominal)):
        if c is None:
            continue
        sh = (nominal_shares if c is nominal and nominal_shares is not None
              else command_shares(c, welch, band=band, omega=omega))
        out[key] = sh
        for a in task.metric_average:
            v = sh[a]
            if worst is None or not (v >= worst[0]):
                worst = (v, a, "the configuration" if c is cfg else "its nominal")
    share, axis, who = worst
    out["share"] = share
    out["valid"] = bool(share >= MIN_COMMAND_SHARE)
    out["reason"] = None if out["valid"] else (
        f"metric_paper withheld: its {welch.segment:g} s {welch.window} Welch segments capture {share:.3f} of the "
        f"{axis} command's in-band energy ({who}; at least {MIN_COMMAND_SHARE} needed: the command is not spread "
        f"over the record the estimator averages; force_metric_paper to report it anyway)")
    return out


def interp_matrix(x_from, x_to) -> np.ndarray:
    """(len(x_to), len(x_from)) matrix of linear interpolation (``np.interp``: constant
    beyond either end)."""
    x_from = np.asarray(x_from, float)
    eye = np.eye(x_from.size)
    return np.stack([np.interp(np.asarray(x_to, float), x_from, eye[j]) for j in range(x_from.size)], axis=1)


def welch_hqsf(cu, cc, welch_omega, omega=METRIC_OMEGA) -> np.ndarray:
    """|P_cu| / P_cc on the Welch bins ``welch_omega``, interpolated linearly onto ``omega``
    (below the first bin: that bin's value).  ``cu``, ``cc``: (..., n_bins); NaN where
    P_cc = 0 (a diverged, zeroed record)."""
    cu, cc = np.asarray(cu), np.asarray(cc, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = np.where(cc > 0, np.abs(cu) / np.where(cc > 0, cc, 1.0), np.nan)
    return h @ interp_matrix(welch_omega, omega).T


def per_seed_paper_metric(cu, cc, alive, cu_ref, cc_ref, alive_ref, welch_omega, *, omega=METRIC_OMEGA,
                          band=BAND) -> np.ndarray:
    """Eq. 9 of record k (``cu``, ``cc``: (seeds, 2, n_bins)) against reference record k, per
    seed (NaN where either record diverged)."""
    H = welch_hqsf(cu, cc, welch_omega, omega)
    Hr = welch_hqsf(cu_ref, cc_ref, welch_omega, omega)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = fidelity_metric(H, Hr, np.asarray(omega), band)
    ok = np.asarray(alive, bool) & np.asarray(alive_ref, bool) & np.isfinite(m)
    return np.where(ok, m, np.nan)


def _summary(v: np.ndarray, n_boot: int, seed: int) -> tuple:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return (None,) * 5 + (0,)
    lo, hi = bootstrap_ci(v, n_boot=n_boot, seed=seed, statistic=np.median)
    return (float(np.median(v)), float(np.percentile(v, 5)), float(np.percentile(v, 95)), lo, hi, int(v.size))


def metric_paper(cu, cc, alive, cu_nom, cc_nom, alive_nom, cu_ind, cc_ind, alive_ind, welch_omega, *,
                 pairing: str = "paired", omega=METRIC_OMEGA, band=BAND, n_boot: int = 2000, seed: int = 0,
                 floor=_UNSET) -> dict:
    """``metric_paper`` of one configuration (see the module docstring).

    Parameters
    ----------
    cu, cc, alive : (seeds, 2, n_bins) complex, (seeds, 2, n_bins), (seeds,) bool
        the configuration's Welch spectra per axis (roll, heave) and the records to use
        (``RolloutResult.welch_cu``, ``welch_cc``; alive and not flagged by the simulated
        verdict).
    cu_nom, cc_nom, alive_nom :
        the nominal on the same seeds (common random numbers).
    cu_ind, cc_ind, alive_ind :
        the independent nominal ensemble (seeds + 10**6), seed k against seed k.
    welch_omega : (n_bins,)
        the bins, rad/s (``RolloutResult.welch_omega``).
    pairing : {'paired', 'independent'}
        [R] seed k against the nominal's seed k (default), or against the independent
        nominal ensemble's seed k.

    Returns
    -------
    dict with exactly the keys ``PAPER_KEYS``: the median over seeds, its 5th and 95th
    percentiles, a bootstrap 95% interval of the median (2000 resamples, RNG seed 0), the
    number of seeds used, the floor (the nominal against the independent ensemble; the
    paired nominal against itself is 0 by construction; ``floor``: that value when already
    computed, :func:`paper_floor`).  With no usable seed, every value but the count is None.
    """
    validate_pairing(pairing)
    ref = (cu_nom, cc_nom, alive_nom) if pairing == "paired" else (cu_ind, cc_ind, alive_ind)
    v = per_seed_paper_metric(cu, cc, alive, *ref, welch_omega, omega=omega, band=band)
    if floor is _UNSET:
        floor = paper_floor(cu_nom, cc_nom, alive_nom, cu_ind, cc_ind, alive_ind, welch_omega, omega=omega, band=band)
    med, p05, p95, lo, hi, n = _summary(v, n_boot, seed)
    return dict(zip(PAPER_KEYS, (med, p05, p95, lo, hi, n, floor)))


def paper_floor(cu_nom, cc_nom, alive_nom, cu_ind, cc_ind, alive_ind, welch_omega, *, omega=METRIC_OMEGA,
                band=BAND) -> float | None:
    """``metric_paper_floor``: the median over seeds of the nominal's record k against the
    independent nominal ensemble's record k (None with no usable seed)."""
    fl = per_seed_paper_metric(cu_nom, cc_nom, alive_nom, cu_ind, cc_ind, alive_ind, welch_omega, omega=omega,
                               band=band)
    fv = fl[np.isfinite(fl)]
    return float(np.median(fv)) if fv.size else None


def metric_paper_from_result(result, index: int, nominal_index: int, nominal_B_index: int, *,
                             pairing: str = "paired", alive=None, band=BAND, omega=METRIC_OMEGA, floor=_UNSET) -> dict:
    """:func:`metric_paper` of configuration ``index`` of a ``RolloutResult`` run with
    ``welch=`` (the nominal at ``nominal_index`` on the same seeds, the independent nominal
    ensemble at ``nominal_B_index``); ``alive`` overrides the configuration's records to use
    (e.g. alive and not flagged by :func:`jaxfid.estimate.stability.simulated_verdict`)."""
    r = result
    if getattr(r, "welch_cu", None) is None:
        raise ValueError("metric_paper: the run has no Welch spectra; simulate with welch= (e.g. welch=True)")
    a = r.alive[index] if alive is None else alive
    i0, iB = nominal_index, nominal_B_index
    return metric_paper(r.welch_cu[index], r.welch_cc[index], a, r.welch_cu[i0], r.welch_cc[i0], r.alive[i0],
                        r.welch_cu[iB], r.welch_cc[iB], r.alive[iB], r.welch_omega, pairing=pairing, omega=omega,
                        band=band, floor=floor)


def paper_floor_from_result(result, nominal_index: int, nominal_B_index: int, *, band=BAND, omega=METRIC_OMEGA):
    """:func:`paper_floor` of a ``RolloutResult`` run with ``welch=`` (the nominal at
    ``nominal_index``, the independent nominal ensemble at ``nominal_B_index``)."""
    r, i0, iB = result, nominal_index, nominal_B_index
    return paper_floor(r.welch_cu[i0], r.welch_cc[i0], r.alive[i0], r.welch_cu[iB], r.welch_cc[iB], r.alive[iB],
                       r.welch_omega, omega=omega, band=band)

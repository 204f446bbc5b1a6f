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

References
----------
Hess & Siwakosit (2001), Eqs. 8-9, Table 3, Figs. 15-16; Welch (1967).
"""

from __future__ import annotations

import numpy as np

from ..config import BAND, METRIC_OMEGA, validate_pairing
from .metric import bootstrap_ci, fidelity_metric

__all__ = ["PAPER_KEYS", "welch_hqsf", "interp_matrix", "per_seed_paper_metric", "metric_paper",
           "metric_paper_from_result"]

#: the keys of :func:`metric_paper`, in table3.csv column order
PAPER_KEYS = ("metric_paper", "metric_paper_p05", "metric_paper_p95", "metric_paper_ci_low", "metric_paper_ci_high",
              "metric_paper_seeds", "metric_paper_floor")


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
                 pairing: str = "paired", omega=METRIC_OMEGA, band=BAND, n_boot: int = 2000, seed: int = 0) -> dict:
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
    paired nominal against itself is 0 by construction).  With no usable seed, every
    value but the count is None.
    """
    validate_pairing(pairing)
    ref = (cu_nom, cc_nom, alive_nom) if pairing == "paired" else (cu_ind, cc_ind, alive_ind)
    v = per_seed_paper_metric(cu, cc, alive, *ref, welch_omega, omega=omega, band=band)
    fl = per_seed_paper_metric(cu_nom, cc_nom, alive_nom, cu_ind, cc_ind, alive_ind, welch_omega, omega=omega,
                               band=band)
    med, p05, p95, lo, hi, n = _summary(v, n_boot, seed)
    fv = fl[np.isfinite(fl)]
    return dict(zip(PAPER_KEYS, (med, p05, p95, lo, hi, n, float(np.median(fv)) if fv.size else None)))


def metric_paper_from_result(result, index: int, nominal_index: int, nominal_B_index: int, *,
                             pairing: str = "paired", alive=None, band=BAND, omega=METRIC_OMEGA) -> dict:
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
                        band=band)

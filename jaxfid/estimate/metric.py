"""Fidelity metric (paper's Eq. 9; SPEC 8).

    fidelity metric = (1/n) sum_i [ integral |HQSF_sim,i - HQSF_nom,i| dw / integral HQSF_nom,i dw ]

over the n = 2 inner axes (roll, heave), linear magnitude on a linear frequency axis [P],
trapezoidal over ``band`` [R: 0.1-10 rad/s].

Two versions (SPEC 8):

* ``metric`` -- from the ensemble (H1) HQSFs of the configuration and of the nominal;
* ``metric_mean`` -- the mean over seeds of the per-record metric, seed k of the
  configuration against seed k of an independent nominal ensemble (disjoint seeds), with
  a bootstrap 95% interval.

Each has a noise floor: the same computation for the nominal against a second, disjoint
nominal ensemble.
"""

from __future__ import annotations

import numpy as np

from .hqsf import ensemble_hqsf, per_record_hqsf

__all__ = ["BAND", "axis_metric", "fidelity_metric", "bootstrap_ci", "ensemble_metric", "per_record_metric"]

from ..config import BAND  # [R] integration range, rad/s


def _band_mask(omega, band):
    lo, hi = band
    if not (lo < hi):
        raise ValueError(f"band must be (low, high) with low < high, got {band}")
    if lo < omega.min() - 1e-9 or hi > omega.max() + 1e-9:
        raise ValueError(f"band {band} rad/s lies outside the HQSF grid {omega.min():.3g}-{omega.max():.3g} rad/s")
    return (omega >= lo - 1e-9) & (omega <= hi + 1e-9)


def axis_metric(H_sim: np.ndarray, H_nom: np.ndarray, omega: np.ndarray, band=BAND) -> np.ndarray:
    """Delta area / normalizing area along the last axis (frequency)."""
    omega = np.asarray(omega)
    m = _band_mask(omega, band)
    w = omega[m]
    num = np.trapezoid(np.abs(np.asarray(H_sim)[..., m] - np.asarray(H_nom)[..., m]), w, axis=-1)
    den = np.trapezoid(np.asarray(H_nom)[..., m], w, axis=-1)
    return num / den


def fidelity_metric(H_sim: np.ndarray, H_nom: np.ndarray, omega: np.ndarray, band=BAND) -> np.ndarray:
    """Eq. 9: mean over the axis dimension (second to last) of :func:`axis_metric`."""
    return axis_metric(H_sim, H_nom, omega, band).mean(axis=-1)


def bootstrap_ci(x: np.ndarray, *, level: float = 0.95, n_boot: int = 2000, seed: int = 0,
                 statistic=np.mean) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic`` (default the mean; any reduction taking
    ``axis=``, e.g. ``np.median``) of ``x`` (deterministic: fixed ``seed``)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return (np.nan, np.nan)
    if x.size == 1:
        return (float(x[0]), float(x[0]))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(n_boot, x.size))
    means = x[idx].mean(axis=1) if statistic is np.mean else statistic(x[idx], axis=1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def ensemble_metric(C, U, alive, C_nom, U_nom, alive_nom, omega, band=BAND) -> dict:
    """``metric`` (ensemble version) and its per-axis values.

    C, U : (seeds, 2, n_omega) DFTs of c and u_m; ``alive`` (seeds,) selects the records.
    """
    H = ensemble_hqsf(C, U, weights=alive, axis=0)  # (2, n_omega)
    Hn = ensemble_hqsf(C_nom, U_nom, weights=alive_nom, axis=0)
    per_axis = axis_metric(H, Hn, omega, band)
    return {"metric": float(per_axis.mean()), "metric_roll": float(per_axis[0]), "metric_heave": float(per_axis[1]),
            "hqsf": H, "hqsf_nominal": Hn}


def per_record_metric(C, U, alive, C_ref, U_ref, alive_ref, omega, band=BAND) -> np.ndarray:
    """Per-record metric of seed k against reference seed k (NaN where either diverged)."""
    H = per_record_hqsf(C, U)  # (seeds, 2, n_omega)
    Hr = per_record_hqsf(C_ref, U_ref)
    m = fidelity_metric(H, Hr, omega, band)
    ok = np.asarray(alive, bool) & np.asarray(alive_ref, bool) & np.isfinite(m)
    return np.where(ok, m, np.nan)

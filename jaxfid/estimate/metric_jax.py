"""The ensemble fidelity metric in ``jnp`` (issue 16 item 1), differentiable in the
rollout's DFTs: a twin of :func:`jaxfid.estimate.hqsf.ensemble_hqsf` and
:func:`jaxfid.estimate.metric.ensemble_metric` (the numpy functions Table 3 uses are
unchanged; ``tests/test_gradient.py`` checks the twins equal them).

    H1 = |sum_k w_k conj(C_k) U_k| / sum_k w_k |C_k|^2           (SPEC 8, ensemble)
    metric = mean over axes of  trapz |H - H_nom| / trapz H_nom    (Eq. 9, over the band)
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..config import BAND
from .metric import _band_mask

__all__ = ["ensemble_hqsf_jnp", "axis_metric_jnp", "ensemble_metric_jnp"]


def ensemble_hqsf_jnp(dft, weights):
    """H1 over records from the rollout's ``Reductions.dft`` (B, 2 n_axes, n_omega, 2)
    ([Re, Im] of each axis' command, then each axis' numerator) with 0/1 ``weights``
    (B,): (n_axes, n_omega).  Where no record is weighted the result is NaN, as numpy's."""
    na = dft.shape[1] // 2
    w = jnp.asarray(weights, dft.dtype)[:, None, None]
    cr, ci = dft[:, :na, :, 0], dft[:, :na, :, 1]
    ur, ui = dft[:, na:, :, 0], dft[:, na:, :, 1]
    nr = jnp.sum(w * (cr * ur + ci * ui), axis=0)  # conj(C) U
    ni = jnp.sum(w * (cr * ui - ci * ur), axis=0)
    den = jnp.sum(w * (cr * cr + ci * ci), axis=0)
    ok = den > 0
    return jnp.where(ok, jnp.sqrt(nr * nr + ni * ni) / jnp.where(ok, den, 1.0), jnp.nan)


def axis_metric_jnp(H, H_nom, omega, band=BAND):
    """Delta area over normalising area along the last axis (:func:`jaxfid.estimate.metric.axis_metric`)."""
    omega = np.asarray(omega, float)
    m = _band_mask(omega, band)
    w = jnp.asarray(omega[m])
    Hs, Hn = H[..., m], jnp.asarray(H_nom)[..., m]
    return jnp.trapezoid(jnp.abs(Hs - Hn), w, axis=-1) / jnp.trapezoid(Hn, w, axis=-1)


def ensemble_metric_jnp(dft, weights, H_nom, omega, band=BAND, *, average=None):
    """``metric`` (ensemble version) of records ``dft`` (weights: the stable seeds) against
    the nominal's ensemble HQSF ``H_nom`` (n_axes, n_omega), the mean over the axes
    ``average`` (indices; default all).  Returns ``(metric, per_axis)``."""
    per_axis = axis_metric_jnp(ensemble_hqsf_jnp(dft, weights), H_nom, omega, band)
    avg = per_axis if average is None else per_axis[np.asarray(average, int)]
    return jnp.mean(avg), per_axis

"""Handling-qualities sensitivity function HQSF = |U_M / C (j w)| (paper's Eq. 8; SPEC 8).

* :func:`analytic_hqsf` -- from the linear loop, cues off, delays exact
  (``exp(-j w tau)``), both outer loops open at C (phi_c for roll, hdot_c for heave).
* :func:`ensemble_hqsf`, :func:`per_record_hqsf` -- from the single-frequency DFTs of
  c(t) and u_m(t) that the rollout accumulates inside its scan
  (:mod:`jaxfid.kernel.rollout`): the ensemble H1 estimate
  ``|sum_k conj(C_k) U_k| / sum_k |C_k|^2`` and the per-record ratio ``|U_k / C_k|``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["METRIC_OMEGA", "analytic_hqsf", "ensemble_hqsf", "per_record_hqsf", "HQSF_COMMAND"]

from ..config import METRIC_OMEGA  # [R] the metric's frequency grid (SPEC 8)
#: Inner-loop command C and proprioceptive signal U_M per axis.
HQSF_COMMAND = {"roll": ("phi_c", "u_m_roll"), "heave": ("hdot_c", "u_m_heave")}


def analytic_hqsf(net, axis: str, omega=METRIC_OMEGA, *, hold_ts: float | None = None) -> np.ndarray:
    """|U_M / C (j w)| of ``axis`` ('roll' or 'heave') for the network ``net``.

    Parameters
    ----------
    net : jaxfid.model.network.Network
        from :func:`jaxfid.model.loop.build_network` (any motion kind and delays).
    hold_ts : float, optional
        include each cue's sample-and-hold as its ts/2 delay (SPEC 6) instead of a wire.

    References
    ----------
    Hess & Siwakosit (2001), Eq. 8.
    """
    if axis not in HQSF_COMMAND:
        raise ValueError(f"hqsf: unknown axis {axis!r}; expected 'roll' or 'heave'")
    c, um = HQSF_COMMAND[axis]
    cut = net.cut("phi_c", "hdot_c")
    kw = {"cues": "hold_delay", "ts": hold_ts} if hold_ts else {"cues": "off"}
    core = cut.core(delays="port", **kw)
    H = core.freqresp(omega, externals=[c])
    return np.abs(H[:, core.index(um), 0])


def ensemble_hqsf(C: np.ndarray, U: np.ndarray, weights: np.ndarray | None = None, axis: int = 0) -> np.ndarray:
    """H1 estimate over records: ``|sum conj(C) U| / sum |C|^2`` along ``axis``.

    ``weights`` (0/1 per record) drops diverged records.
    """
    C = np.asarray(C)
    U = np.asarray(U)
    if weights is not None:
        w = np.asarray(weights, float)
        shape = [1] * C.ndim
        shape[axis] = -1
        w = w.reshape(shape)
    else:
        w = 1.0
    num = np.sum(w * np.conj(C) * U, axis=axis)
    den = np.sum(w * np.abs(C) ** 2, axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, np.abs(num) / np.where(den > 0, den, 1.0), np.nan)


def per_record_hqsf(C: np.ndarray, U: np.ndarray) -> np.ndarray:
    """|U / C| of each record (the paper's jagged HQSFs, Figs. 15-16)."""
    C = np.asarray(C)
    U = np.asarray(U)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.abs(U) / np.abs(C)

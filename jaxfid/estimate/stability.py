"""Stability verdicts (SPEC 8): linear (one-hold-period map) and simulated (per seed).

(a) **linear**: the noise-free discrete loop is linear and periodic with the hold period.
    Its state -- LTI states, every delay register, the held values -- evolves by one map
    at the sampling step and another at the other steps; the one-period map
    ``Phi = F^(N-1) F_s`` has every eigenvalue inside the unit circle iff the loop is
    stable.
(b) **simulated**: the fraction of seeds whose state left the bound or whose envelope grew
    faster than ``growth_rate`` (1/s) over the last ``growth_window`` of the run.

``status`` is 'unstable' when (a) says unstable or most seeds diverge [P: the paper's
"Unstable"]: slow unstable modes (configuration 9 grows at about +0.02/s) escape any
finite run.
"""

from __future__ import annotations

import numpy as np

from ..discrete import EXT_SIGNALS, OUT_SIGNALS, DiscreteModel

__all__ = ["step_maps", "period_map", "linear_verdict", "discrete_statespace", "envelope_growth", "simulated_verdict", "combined_status"]


def step_maps(md: DiscreteModel, sample: bool):
    """Linear map of one noise-free step: ``z' = F z + G e``, ``out = H z + J e``.

    z = [x, write-first registers, read-first registers, held]; e = [y_c, ydot_c, h_c];
    out = OUT_SIGNALS.
    """
    lay = md.layout
    n = lay.n
    nwf, nrf, nh = md.n_wf, md.n_rf, lay.n_hold
    # register offsets
    off = n
    wf_off = []
    for k in nwf:
        wf_off.append(off)
        off += int(k)
    rf_off = []
    for k in nrf:
        rf_off.append(off)
        off += int(k)
    h_off = off
    nz = off + nh
    ne = len(EXT_SIGNALS)
    s_wf, s_rf, s_held, s_mult, s_ext = lay.u_slices()
    m = lay.m
    # u = Uz z + Ue e (mult = 0: noise free)
    Uz = np.zeros((m, nz))
    Ue = np.zeros((m, ne))
    Cw = md.C[md.wf_in_rows]
    for i, k in enumerate(nwf):
        if k == 0:
            Uz[s_wf.start + i, :n] = Cw[i]
        else:
            Uz[s_wf.start + i, wf_off[i] + int(k) - 1] = 1.0
    for i, k in enumerate(nrf):
        Uz[s_rf.start + i, rf_off[i] + int(k) - 1] = 1.0
    Ue[s_ext] = np.eye(ne)
    if nh:
        if sample:
            # held = Ch x + Dh u; u's held part is held itself (nilpotent by the level order)
            Ch = md.C[md.hold_in_rows]
            Dh = md.D[md.hold_in_rows]
            Dhh = Dh[:, s_held]
            Uo_z = Uz.copy()
            Uo_e = Ue.copy()
            Uo_z[s_held] = 0.0
            rhs_z = np.hstack([Ch, np.zeros((nh, nz - n))]) + Dh @ Uo_z
            rhs_e = Dh @ Uo_e
            inv = np.linalg.inv(np.eye(nh) - Dhh)
            Hz, He = inv @ rhs_z, inv @ rhs_e
        else:
            Hz = np.zeros((nh, nz))
            Hz[:, h_off:h_off + nh] = np.eye(nh)
            He = np.zeros((nh, ne))
        Uz[s_held] = Hz
        Ue[s_held] = He
    Xz = np.hstack([np.eye(n), np.zeros((n, nz - n))])
    F = np.zeros((nz, nz))
    G = np.zeros((nz, ne))
    F[:n] = md.Ad @ Xz + md.Bd @ Uz
    G[:n] = md.Bd @ Ue
    for i, k in enumerate(nwf):
        k = int(k)
        if k == 0:
            continue
        o = wf_off[i]
        F[o, :n] = Cw[i]
        for j in range(1, k):
            F[o + j, o + j - 1] = 1.0
    Crf, Drf = md.C[md.rf_in_rows], md.D[md.rf_in_rows]
    for i, k in enumerate(nrf):
        k = int(k)
        o = rf_off[i]
        F[o] = np.hstack([Crf[i], np.zeros(nz - n)]) + Drf[i] @ Uz
        G[o] = Drf[i] @ Ue
        for j in range(1, k):
            F[o + j, o + j - 1] = 1.0
    if nh:
        F[h_off:h_off + nh] = Uz[s_held]
        G[h_off:h_off + nh] = Ue[s_held]
    Co, Do = md.C[md.out_rows], md.D[md.out_rows]
    H = np.hstack([Co, np.zeros((len(OUT_SIGNALS), nz - n))]) + Do @ Uz
    J = Do @ Ue
    return F, G, H, J


def period_map(md: DiscreteModel) -> np.ndarray:
    """One-hold-period map of the noise-free loop (sampling step first)."""
    if md.layout.n_hold == 0:
        return step_maps(md, False)[0]
    Fs = step_maps(md, True)[0]
    F = step_maps(md, False)[0]
    return np.linalg.matrix_power(F, md.layout.period - 1) @ Fs


def linear_verdict(md: DiscreteModel) -> dict:
    """``{'stable': bool, 'spectral_radius': float, 'growth_per_s': float}``."""
    ev = np.linalg.eigvals(period_map(md))
    rho = float(np.abs(ev).max())
    T = md.cfg.dt * md.layout.period
    return {"stable": bool(rho < 1.0), "spectral_radius": rho, "growth_per_s": float(np.log(rho) / T)}


def discrete_statespace(md: DiscreteModel):
    """The cues-off discrete loop as a ``control.StateSpace`` with ``dt`` (delay registers
    included): inputs y_c, ydot_c, h_c; outputs OUT_SIGNALS."""
    import control

    if md.layout.n_hold:
        raise ValueError("discrete_statespace: build the model with cues=False (holds are time-varying)")
    F, G, H, J = step_maps(md, False)
    return control.ss(F, G, H, J, md.cfg.dt, inputs=list(EXT_SIGNALS), outputs=list(OUT_SIGNALS))


def envelope_growth(env: np.ndarray, t0: float, t1: float, start: float, window: float) -> np.ndarray:
    """Slope (1/s) of the log envelope over its segments that begin after ``start`` s and lie
    in the last ``window`` fraction of the run [t0, t1]; NaN when fewer than 3 qualify
    (the run is too short for a growth test: only the bound applies)."""
    nseg = env.shape[-1]
    edges = t0 + (t1 - t0) * np.arange(nseg + 1) / nseg
    use = (edges[:-1] >= start - 1e-9) & (edges[:-1] >= t1 - window * (t1 - t0) - 1e-9)
    if use.sum() < 3:
        return np.full(env.shape[:-1], np.nan)
    x = 0.5 * (edges[:-1] + edges[1:])[use]
    x = x - x.mean()
    y = np.log(np.maximum(env[..., use], 1e-300))
    return np.sum((y - y.mean(axis=-1, keepdims=True)) * x, axis=-1) / np.sum(x * x)


def simulated_verdict(alive: np.ndarray, env: np.ndarray, cfg) -> dict:
    """Per-seed divergence: bound left (``~alive``) or envelope growth above
    ``cfg.growth_rate`` (1/s) after ``cfg.growth_start`` s, over the last
    ``cfg.growth_window`` of the run [R: all three are SimConfig parameters]."""
    t0 = -cfg.lead_in
    t1 = cfg.steps * cfg.dt - cfg.lead_in
    slope = envelope_growth(env, t0, t1, cfg.growth_start, cfg.growth_window)
    grows = np.where(np.isfinite(slope), slope > cfg.growth_rate, False)
    diverged = (~alive) | grows
    return {"diverged": diverged, "unstable_fraction": float(diverged.mean()) if diverged.size else 0.0,
            "growth_slope": slope}


def combined_status(linear_stable: bool, unstable_fraction: float) -> str:
    """SPEC 8: 'unstable' when the linear verdict is unstable or most seeds diverge."""
    return "unstable" if (not linear_stable or unstable_fraction > 0.5) else "stable"

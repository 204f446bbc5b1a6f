"""Baselines for the rollout benchmark (issue 6): other implementations of the scan of
``jaxfid.kernel.rollout``, not of the model.

* :func:`numpy_rollout`: the same discrete closed loop in NumPy, batched over seeds with a
  Python loop over steps -- one fused product ``[x, u] @ M`` per step (the unpadded step
  matrix of :meth:`jaxfid.discrete.DiscreteModel.system`), ring buffers for the delay
  lines, the cue holds sampled in their build-time levels at each period's first step,
  the clipped noise multipliers drawn from the same keys
  (:func:`jaxfid.model.visual_cue.noise_key`, :func:`jaxfid.model.visual_cue.hold_multipliers`), the
  divergence test at each period's end and the single-frequency DFTs accumulated per
  period.  It takes the step matrices, the layout, the hold levels and the commands
  from jaxfid, so it checks the scan machinery (step blocks, delay windows, the factored
  DFT, tiles, divergence), not the model's wiring: the benchmark's ``numpy_ratio``
  baseline, and a second reference for ``tests/test_performance.py`` beside the JAX one
  (:mod:`jaxfid.kernel.reference`).  The wiring is checked against independent models
  elsewhere (``tests/reference_loop.py``; the cues against
  :func:`jaxfid.model.visual_cue.run` in ``tests/test_kernel_reference.py``).
* :func:`naive_dlsim`: the naive floor, one seed at a time through
  ``scipy.signal.dlsim`` on the *linear part alone* -- the noise-free loop with holds
  frozen and delay lines as shift registers (:func:`jaxfid.estimate.stability.step_maps`).  It
  cannot close the nonlinear loop (holds, noise); it only prices the approach.
"""

from __future__ import annotations

import numpy as np

from jaxfid.config import METRIC_OMEGA
from jaxfid.discrete import DiscreteModel, commands_for
from jaxfid.kernel.rollout import N_SEGMENTS

__all__ = ["numpy_rollout", "noise_multipliers", "naive_dlsim", "useful_flops", "blas_threads"]


class blas_threads:
    """``with blas_threads(n):`` numpy's OpenBLAS on n threads (ctypes; a no-op when the
    library is not found).  On a busy 2-core machine one thread is often faster for the
    reference's small per-step products than two that wait for each other."""

    def __init__(self, n: int):
        self.n, self.lib, self.old = int(n), None, None
        try:
            import ctypes
            import glob
            import os

            libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*"))
            if libs:
                lib = ctypes.CDLL(libs[0])
                self.lib = (lib.scipy_openblas_set_num_threads64_, lib.scipy_openblas_get_num_threads64_)
        except (OSError, AttributeError):
            self.lib = None

    def __enter__(self):
        if self.lib:
            self.old = self.lib[1]()
            self.lib[0](self.n)
        return self

    def __exit__(self, *exc):
        if self.lib and self.old:
            self.lib[0](self.old)


def useful_flops(md: DiscreteModel) -> int:
    """2 x rows x columns of the unpadded fused step matrix ``[x, u] @ M``."""
    r, c = md.system().M.shape
    return 2 * r * c


def noise_multipliers(md: DiscreteModel, seeds, n_holds: int) -> np.ndarray:
    """(n_holds, B, n_hold) multipliers r_j = sqrt(dvar/kappa) clip(z_j) from the seeds' keys."""
    import jax

    from jaxfid.kernel.rollout import seed_keys
    from jaxfid.model.visual_cue import clip_variance, hold_multipliers

    lay = md.layout
    if lay.n_hold == 0:
        return np.zeros((n_holds, len(seeds), 0))
    keys = seed_keys(seeds, lay.hold_channels)  # (B, n_hold, 2)
    kap = clip_variance(md.cfg.clip)
    f = jax.jit(jax.vmap(lambda j: hold_multipliers(keys, j, md.dvar, md.cfg.clip, kap)))
    return np.asarray(f(np.arange(n_holds)))


def numpy_rollout(md: DiscreteModel, seeds, *, omega=METRIC_OMEGA, commands=None, dtype=np.float64,
                  multipliers: np.ndarray | None = None) -> dict:
    """The closed loop of ``md`` for ``seeds`` in NumPy (see the module docstring).

    Returns ``C``, ``U`` (B, 2, n_omega) complex, ``rms_err``, ``max_err`` (B, 2), ``peak``,
    ``env`` (B, N_SEGMENTS), ``alive``, ``diverge_step`` like :class:`jaxfid.studies.engine.RolloutResult`
    (one configuration).
    """
    cfg, lay = md.cfg, md.layout
    cmds = commands if commands is not None else commands_for(cfg)
    steps, dt, N = cmds.time.size, cfg.dt, lay.period
    P = -(-steps // N)
    B = len(seeds)
    sysd = md.system()
    M = sysd.M.astype(dtype)
    Mh = [a.astype(dtype) for a in sysd.Mh]
    n, nwf, nrf, nh, no = lay.n, lay.n_wf, lay.n_rf, lay.n_hold, lay.n_out
    s_wf, s_rf, s_held, s_mult, s_ext = lay.u_slices()
    n_wf, n_rf = md.n_wf.astype(int), md.n_rf.astype(int)
    Lw, Lr = int(n_wf.max(initial=0)) + 1, int(n_rf.max(initial=1))
    r_all = multipliers if multipliers is not None else noise_multipliers(md, seeds, P)
    r_all = r_all.astype(dtype)
    ext = cmds.as_inputs().astype(dtype)
    ydes = np.stack([cmds.y_des, cmds.h_des], axis=1).astype(dtype)
    om = np.asarray(omega, float)
    iY, iH = 4, 5  # OUT_SIGNALS: phi_c, hdot_c, u_m_roll, u_m_heave, y, h, ...
    env_sig = [i for i in range(no) if i not in (iY, iH)]
    x = np.zeros((B, n), dtype)
    wf_in = np.zeros((B, nwf), dtype)
    buf_wf = np.zeros((nwf, Lw, B), dtype)  # channel-major: a read is one row per line
    buf_rf = np.zeros((nrf, Lr, B), dtype)
    held = np.zeros((B, nh), dtype)
    r = np.zeros((B, nh), dtype)
    xu = np.zeros((B, n + lay.m), dtype)
    a_wf, a_rf = np.arange(nwf), np.arange(nrf)
    o_wf, o_rf, o_h, o_m, o_e = (slice(n + s.start, n + s.stop) for s in (s_wf, s_rf, s_held, s_mult, s_ext))
    dft = np.zeros((B, 4, 2 * om.size), dtype)
    sse = np.zeros((B, 2), dtype)
    maxerr = np.zeros((B, 2), dtype)
    peak = np.zeros(B, dtype)
    env = np.zeros((B, N_SEGMENTS), dtype)
    alive = np.ones(B, bool)
    dstep = np.full(B, -1, np.int64)
    outs = np.zeros((N, B, no), dtype)
    t0 = cmds.time[0]
    for j in range(P):
        for i in range(N):
            k = j * N + i
            e = ext[min(k, steps - 1)]
            buf_wf[:, k % Lw] = wf_in.T
            xu[:, :n] = x
            xu[:, o_wf] = buf_wf[a_wf, (k - n_wf) % Lw].T
            xu[:, o_rf] = buf_rf[a_rf, (k - n_rf) % Lr].T
            xu[:, o_h] = held
            xu[:, o_m] = held * r
            xu[:, o_e] = e
            if i == 0 and nh:
                for lev, H in zip(lay.hold_levels, Mh):
                    held[:, list(lev)] = xu @ H
                    xu[:, o_h] = held
                    xu[:, o_m] = held * r
                r = r_all[j]
                xu[:, o_m] = held * r
            z = xu @ M
            x = z[:, :n]
            wf_in = z[:, n:n + nwf]
            buf_rf[:, k % Lr] = z[:, n + nwf:n + nwf + nrf].T
            outs[i] = z[:, n + nwf + nrf:]
        # the period's reductions (SPEC 8): DFT on the metric grid, errors, envelope, divergence
        kk = j * N + np.arange(N)
        real = kk < steps
        w = real * dt
        ph = np.outer(t0 + dt * kk, om)
        E = np.concatenate([np.cos(ph), -np.sin(ph)], axis=1) * w[:, None]  # (N, 2 n_omega)
        af = alive.astype(dtype)
        S = outs[:, :, :4] * af[None, :, None]
        dft += (S.reshape(N, B * 4).T @ E).reshape(B, 4, -1)
        yd = ydes[np.minimum(kk, steps - 1)]
        err = (outs[:, :, [iY, iH]] - yd[:, None, :]) * real[:, None, None]
        sse += np.sum(err**2, axis=0) * af[:, None]
        maxerr = np.maximum(maxerr, np.max(np.abs(err), axis=0) * af[:, None])
        xabs = np.max(np.abs(x), axis=1)
        with np.errstate(invalid="ignore"):
            sig = np.maximum(np.max(np.abs(outs[:, :, env_sig]) * real[:, None, None], axis=(0, 2)),
                             np.max(np.abs(err), axis=(0, 2)))
            bad = ~np.isfinite(xabs) | ~np.isfinite(sig) | (xabs > cfg.bound)
        newly = alive & bad
        alive = alive & ~bad
        peak = np.where(alive, np.maximum(peak, xabs), peak)
        seg = (j * N_SEGMENTS) // P
        env[alive, seg] = np.maximum(env[alive, seg], sig[alive])
        dstep[newly] = (j + 1) * N
        keep = alive[:, None]
        dft[~alive] = 0.0
        sse = np.where(keep, sse, 0.0)
        maxerr = np.where(keep, maxerr, 0.0)
        x = np.where(keep, x, 0.0)
        wf_in = np.where(keep, wf_in, 0.0)
        held = np.where(keep, held, 0.0)
        buf_wf[:, :, ~alive] = 0.0
        buf_rf[:, :, ~alive] = 0.0
    F = om.size
    d = dft[:, :, :F] + 1j * dft[:, :, F:]
    return {"C": d[:, :2], "U": d[:, 2:], "rms_err": np.sqrt(sse / steps), "max_err": maxerr, "peak": peak,
            "env": env, "alive": alive, "diverge_step": dstep}


def naive_dlsim(md: DiscreteModel, n_seeds: int, *, commands=None) -> dict:
    """``scipy.signal.dlsim`` one seed at a time on the linear part alone (holds frozen,
    noise off, delay lines as shift registers): the naive way's cost, not the model.

    Returns ``states`` (the realisation's state count), ``seconds`` per seed, and the
    outputs of the last seed."""
    import time

    import scipy.signal

    from jaxfid.estimate.stability import step_maps

    cmds = commands if commands is not None else commands_for(md.cfg)
    F, G, H, J = step_maps(md, False)
    u = cmds.as_inputs()
    t0 = time.perf_counter()
    for _ in range(n_seeds):
        _, y, _ = scipy.signal.dlsim((F, G, H, J, md.cfg.dt), u)
    sec = (time.perf_counter() - t0) / n_seeds
    return {"states": F.shape[0], "seconds_per_seed": sec, "outputs": y}

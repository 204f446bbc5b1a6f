"""The closed loop in discrete time: one ``jax.lax.scan``, batched over seeds and configurations.

Shape of the computation (dynamax style, SPEC 11, PERF.md):

* the outer scan runs over hold periods (``ts/dt`` steps); its body draws the cue-noise
  multipliers of that hold (keys from (seed, channel, hold index): common random numbers
  across configurations, batch sizes and chunkings), performs the sampling step and an
  inner scan over the remaining steps of the period;
* every step is a pure function doing one fused matrix product ``[x, u] @ M`` (states,
  next write-first delay inputs, read-first delay inputs and the read-out signals);
  sampling steps add one small product per hold level;
* delay lines are ring buffers whose lengths are *arguments* (a configuration's delays
  never cause a recompile); states are zero-padded to a common size;
* the seed axis is an explicit batch (one GEMM per step for all seeds); configurations
  are ``vmap``-ed on top;
* by default only reductions leave the scan: single-frequency DFTs of c and u_m per axis
  on the metric grid (SPEC 8), tracking-error moments, peak state, an envelope per
  segment, the divergence flag and step.  Full records are opt-in.

A seed whose state leaves ``bound`` (or stops being finite) is marked diverged at the end
of the hold period, its state is zeroed so that nothing overflows, and it is excluded
from every summary; the rest of the batch goes on.
"""

from __future__ import annotations

import functools
import time as _time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .configs import SimConfig
from .discrete import EXT_SIGNALS, OUT_SIGNALS, DiscreteModel, DiscreteSystem, Layout, build_discrete, config_pilot, stack_systems
from .hqsf import METRIC_OMEGA
from .inverse import Commands, command_histories, design_inverse
from .visual_cue import clip_variance, noise_key

__all__ = ["Reductions", "RolloutResult", "shared_inputs", "rollout", "simulate", "commands_for", "N_SEGMENTS", "seed_keys"]

N_SEGMENTS = 12  #: [R] envelope segments per run (growth test)
_DFT_SIG = tuple(OUT_SIGNALS.index(s) for s in ("phi_c", "hdot_c", "u_m_roll", "u_m_heave"))
_Y, _H = OUT_SIGNALS.index("y"), OUT_SIGNALS.index("h")
_ENV_SIG = tuple(i for i, s in enumerate(OUT_SIGNALS) if s not in ("y", "h"))


class Reductions(NamedTuple):
    """Per seed (leading axes: [config,] seed)."""

    dft_re: jnp.ndarray  # (B, 4, n_omega): phi_c, hdot_c, u_m_roll, u_m_heave
    dft_im: jnp.ndarray
    sse: jnp.ndarray  # (B, 2) sum of squared tracking errors y - y_des, h - h_des
    maxerr: jnp.ndarray  # (B, 2)
    peak: jnp.ndarray  # (B,) max |state|
    env: jnp.ndarray  # (B, N_SEGMENTS) max |signal| per segment
    alive: jnp.ndarray  # (B,) bool
    diverge_step: jnp.ndarray  # (B,) int32, -1 if never


class _Carry(NamedTuple):
    x: jnp.ndarray
    wf_in: jnp.ndarray
    buf_wf: jnp.ndarray
    buf_rf: jnp.ndarray
    held: jnp.ndarray
    r: jnp.ndarray
    k: jnp.ndarray
    red: Reductions


class SharedInputs(NamedTuple):
    """Per-period inputs shared by every seed and configuration."""

    ext: jnp.ndarray  # (P, N, 3)
    t: jnp.ndarray  # (P, N)
    ydes: jnp.ndarray  # (P, N, 2)
    mask: jnp.ndarray  # (P, N) 1 on real steps, 0 on padding
    period: jnp.ndarray  # (P,)


def seed_keys(seeds, hold_channels) -> jnp.ndarray:
    """Keys (B, n_hold, 2) from (seed, channel) only (common random numbers)."""
    seeds = jnp.asarray(np.asarray(seeds, dtype=np.int64) % (2**31), dtype=jnp.uint32)
    ch = jnp.asarray(hold_channels, dtype=jnp.uint32)
    if ch.size == 0:
        return jnp.zeros((seeds.shape[0], 0, 2), jnp.uint32)
    return jax.vmap(lambda s: jax.vmap(lambda c: noise_key(s, c))(ch))(seeds)


def shared_inputs(commands: Commands, dt: float, period: int, dtype=jnp.float64) -> SharedInputs:
    steps = commands.time.size
    P = -(-steps // period)
    pad = P * period - steps
    def prep(a):
        a = np.asarray(a, float)
        a = np.concatenate([a, np.repeat(a[-1:], pad, axis=0)], axis=0) if pad else a
        return a.reshape((P, period) + a.shape[1:])
    ext = prep(commands.as_inputs())
    t = (commands.time[0] + dt * np.arange(P * period)).reshape(P, period)
    yd = prep(np.stack([commands.y_des, commands.h_des], axis=1))
    mask = np.concatenate([np.ones(steps), np.zeros(pad)]).reshape(P, period)
    return SharedInputs(jnp.asarray(ext, dtype), jnp.asarray(t, dtype), jnp.asarray(yd, dtype),
                        jnp.asarray(mask, dtype), jnp.arange(P, dtype=jnp.int32))


def _gather_delay(buf, k, n, L):
    idx = jnp.mod(k - n, L)
    return buf[:, idx, jnp.arange(n.shape[0])]


def _rollout_one(lay: Layout, omega: tuple, dt: float, bound: float, kappa: float, clip: float,
                 records: bool, sys: DiscreteSystem, keys, inp: SharedInputs):
    """Rollout of one configuration for a batch of seeds (keys: (B, n_hold, 2))."""
    dtype = sys.M.dtype
    B = keys.shape[0]
    n = lay.n
    s_wf, s_rf, s_held, s_mult, s_ext = lay.u_slices()
    om = jnp.asarray(omega, dtype)
    nf = om.shape[0]
    P = inp.period.shape[0]
    sqrt_dv = jnp.sqrt(sys.dvar / kappa).astype(dtype)

    def u_of(wf_out, rf_out, held, r, ext):
        return jnp.concatenate([wf_out, rf_out, held, held * r, jnp.broadcast_to(ext, (B, ext.shape[-1]))], axis=-1)

    def step(c: _Carry, ext, sample: bool, r_new):
        buf_wf = jax.lax.dynamic_update_index_in_dim(c.buf_wf, c.wf_in, jnp.mod(c.k, lay.L_wf), axis=1)
        wf_out = _gather_delay(buf_wf, c.k, sys.n_wf, lay.L_wf)
        rf_out = _gather_delay(c.buf_rf, c.k, sys.n_rf, lay.L_rf)
        held, r = c.held, c.r
        if sample:
            for lev, Mh in zip(lay.hold_levels, sys.Mh):
                xu = jnp.concatenate([c.x, u_of(wf_out, rf_out, held, r, ext)], axis=-1)
                held = held.at[:, np.array(lev)].set(xu @ Mh)
            r = r_new
        xu = jnp.concatenate([c.x, u_of(wf_out, rf_out, held, r, ext)], axis=-1)
        z = xu @ sys.M
        x_next = z[:, :n]
        wf_next = z[:, n:n + lay.n_wf]
        rf_in = z[:, n + lay.n_wf:n + lay.n_wf + lay.n_rf]
        out = z[:, n + lay.n_wf + lay.n_rf:]
        buf_rf = jax.lax.dynamic_update_index_in_dim(c.buf_rf, rf_in, jnp.mod(c.k, lay.L_rf), axis=1)
        return c._replace(x=x_next, wf_in=wf_next, buf_wf=buf_wf, buf_rf=buf_rf, held=held, r=r, k=c.k + 1), out

    def draw(j):
        if lay.n_hold == 0:
            return jnp.zeros((B, 0), dtype)
        z = jax.vmap(jax.vmap(lambda kk: jax.random.normal(jax.random.fold_in(kk, j))))(keys)
        return (sqrt_dv[None, :] * jnp.clip(z, -clip, clip)).astype(dtype)

    def period_body(c: _Carry, xs):
        ext, t, ydes, mask, j = xs
        r_new = draw(j)
        c, o0 = step(c, ext[0], lay.n_hold > 0, r_new)
        h0 = c.held
        if lay.period > 1:
            def inner(cc, e):
                cc, o = step(cc, e, False, None)
                return cc, (o, cc.held)

            c, (orest, hrest) = jax.lax.scan(inner, c, ext[1:])
            outs = jnp.concatenate([o0[None], orest], axis=0)  # (N, B, n_out)
            helds = jnp.concatenate([h0[None], hrest], axis=0)  # (N, B, n_hold)
        else:
            outs = o0[None]
            helds = h0[None]
        red = c.red
        alive_f = red.alive.astype(dtype)
        w = (mask * dt).astype(dtype)
        ph = t[:, None] * om[None, :]
        cw = jnp.cos(ph) * w[:, None]
        sw = jnp.sin(ph) * w[:, None]
        S = outs[:, :, _DFT_SIG] * alive_f[None, :, None]
        dre = red.dft_re + jnp.einsum("nbs,nf->bsf", S, cw)
        dim = red.dft_im - jnp.einsum("nbs,nf->bsf", S, sw)
        err = jnp.stack([outs[:, :, _Y], outs[:, :, _H]], axis=-1) - ydes[:, None, :]  # (N, B, 2)
        err = err * mask[:, None, None]
        sse = red.sse + jnp.sum(err**2, axis=0) * alive_f[:, None]
        maxerr = jnp.maximum(red.maxerr, jnp.max(jnp.abs(err), axis=0) * alive_f[:, None])
        xabs = jnp.max(jnp.abs(c.x), axis=-1)
        sig = jnp.maximum(jnp.max(jnp.abs(outs[:, :, _ENV_SIG]) * mask[:, None, None], axis=(0, 2)),
                          jnp.max(jnp.abs(err), axis=(0, 2)))
        bad = ~jnp.isfinite(xabs) | ~jnp.isfinite(sig) | (xabs > bound)
        newly = red.alive & bad
        alive = red.alive & ~bad
        peak = jnp.where(alive, jnp.maximum(red.peak, xabs), red.peak)
        seg = (j * N_SEGMENTS) // P
        onehot = (jnp.arange(N_SEGMENTS) == seg).astype(dtype)
        env = jnp.where(alive[:, None], jnp.maximum(red.env, onehot[None, :] * sig[:, None]), red.env)
        dstep = jnp.where(newly, c.k, red.diverge_step)
        keep = alive[:, None]
        c = c._replace(
            x=jnp.where(keep, c.x, 0.0), wf_in=jnp.where(keep, c.wf_in, 0.0),
            buf_wf=jnp.where(keep[:, :, None], c.buf_wf, 0.0), buf_rf=jnp.where(keep[:, :, None], c.buf_rf, 0.0),
            held=jnp.where(keep, c.held, 0.0),
            red=Reductions(jnp.where(keep[:, :, None], dre, 0.0), jnp.where(keep[:, :, None], dim, 0.0),
                           jnp.where(keep, sse, 0.0), jnp.where(keep, maxerr, 0.0), peak, env, alive, dstep),
        )
        return c, ((outs, helds) if records else None)

    z = lambda *s: jnp.zeros(s, dtype)
    red0 = Reductions(z(B, 4, nf), z(B, 4, nf), z(B, 2), z(B, 2), z(B), z(B, N_SEGMENTS),
                      jnp.ones((B,), bool), jnp.full((B,), -1, jnp.int32))
    c0 = _Carry(z(B, n), z(B, lay.n_wf), z(B, lay.L_wf, lay.n_wf), z(B, lay.L_rf, lay.n_rf),
                z(B, lay.n_hold), z(B, lay.n_hold), jnp.zeros((), jnp.int32), red0)
    cT, outs = jax.lax.scan(period_body, c0, (inp.ext, inp.t, inp.ydes, inp.mask, inp.period))
    if records:
        o, h = outs
        outs = jnp.concatenate([o, h], axis=-1)
        outs = outs.reshape((-1,) + outs.shape[2:])  # (steps_padded, B, n_out + n_hold)
    return cT.red, outs


@functools.partial(jax.jit, static_argnames=("lay", "omega", "dt", "bound", "kappa", "clip", "records"))
def rollout(sys: DiscreteSystem, keys, inp: SharedInputs, *, lay: Layout, omega: tuple, dt: float,
            bound: float, kappa: float, clip: float, records: bool = False):
    """Rollout of stacked configurations (leading axis of ``sys`` and ``keys``)."""
    f = functools.partial(_rollout_one, lay, omega, dt, bound, kappa, clip, records)
    return jax.vmap(f, in_axes=(0, 0, None))(sys, keys, inp)


# -- high level -----------------------------------------------------------------------
@functools.lru_cache(maxsize=8)
def _design(heave_yfs, roll_cue_on, lateral_text_reading, tau0, pade_order, w_q, w_h):
    from .discrete import pilot_for
    return design_inverse(pilot_for(heave_yfs, roll_cue_on, lateral_text_reading, tau0), pade_order=pade_order, w_q=w_q, w_h=w_h)


@functools.lru_cache(maxsize=8)
def _commands(key: tuple, steps: int, dt: float, lead_in: float) -> Commands:
    return command_histories(steps, dt, lead_in, design=_design(*key))


def commands_for(cfg: SimConfig) -> Commands:
    """The nominal commands shared by every configuration with ``cfg``'s model switches."""
    key = (cfg.heave_yfs, cfg.roll_cue_on, cfg.lateral_text_reading, cfg.tau0, cfg.pade_order, cfg.w_q, cfg.w_h)
    return _commands(key, cfg.steps, cfg.dt, cfg.lead_in)


class RolloutResult(NamedTuple):
    """numpy results of :func:`simulate` (leading axes: config, seed)."""

    configs: list
    seeds: np.ndarray
    omega: np.ndarray
    C: np.ndarray  # (n_cfg, B, 2, n_omega) complex DFT of phi_c, hdot_c
    U: np.ndarray  # (n_cfg, B, 2, n_omega) complex DFT of u_m_roll, u_m_heave
    rms_err: np.ndarray  # (n_cfg, B, 2) RMS tracking error y, h (ft)
    max_err: np.ndarray  # (n_cfg, B, 2)
    peak: np.ndarray
    env: np.ndarray  # (n_cfg, B, N_SEGMENTS)
    alive: np.ndarray  # (n_cfg, B) bool
    diverge_step: np.ndarray
    records: dict | None
    models: list
    commands: Commands
    timing: dict


def _chunk_key(configs, seeds_chunk, omega, dtype, records) -> str:
    import hashlib
    import json

    from . import __version__
    from .configs import config_to_dict

    blob = json.dumps({"v": __version__, "cfg": [config_to_dict(c) for c in configs], "seeds": seeds_chunk.tolist(),
                       "omega": [float(w) for w in omega], "dtype": dtype, "records": records}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _save_atomic(path, **arrays):
    import os
    import tempfile

    d = os.path.dirname(str(path)) or "."
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp.npz")
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def simulate(configs: list[SimConfig], seeds, *, records: bool = False, dtype="float64",
             chunk: int | None = None, omega=METRIC_OMEGA, progress=None, cache_dir=None,
             commands: Commands | None = None) -> RolloutResult:
    """Simulate configurations (same model switches, dt, duration) for ``seeds``.

    ``seeds`` is one array used by every configuration (common random numbers) or a list
    of equally long arrays, one per configuration (an independent nominal ensemble is a
    configuration with its own seeds).  Seeds run in chunks of ``chunk`` (default: all);
    results are identical for any chunking because noise depends only on (seed, channel,
    hold).  ``progress(done, total)`` is called after each chunk.  With ``cache_dir``
    each finished chunk is written there atomically (write, then rename) and a rerun loads
    it instead of recomputing: an interrupted run loses at most the chunk in flight.
    """
    configs = list(configs)
    c0 = configs[0]
    for c in configs[1:]:
        if c.model_key() != c0.model_key() or c.cues != c0.cues or c.ts != c0.ts or c.clip != c0.clip or c.bound != c0.bound:
            raise ValueError(f"simulate: configuration {c.name!r} differs from {c0.name!r} in model switches, dt, duration, ts, cues, clip or bound; run them separately")
    if isinstance(seeds, (list, tuple)) and len(seeds) and np.ndim(seeds[0]) == 1:
        seed_sets = [np.asarray(x, dtype=np.int64) for x in seeds]
        if len(seed_sets) != len(configs) or len({x.size for x in seed_sets}) != 1:
            raise ValueError("simulate: give one seed array per configuration, all of the same length")
    else:
        s1 = np.asarray(seeds, dtype=np.int64).reshape(-1)
        seed_sets = [s1] * len(configs)
    seeds = np.stack(seed_sets)  # (n_cfg, B)
    dt_ = jnp.float32 if dtype == "float32" else jnp.float64
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    t0 = _time.perf_counter()
    models = [build_discrete(c) for c in configs]
    lay, sys = stack_systems(models)
    sys = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt_) if np.asarray(a).dtype.kind == "f" else jnp.asarray(a), sys)
    cmds = commands if commands is not None else commands_for(c0)
    if cmds.time.size != c0.steps:
        raise ValueError(f"simulate: commands have {cmds.time.size} steps, the configuration {c0.steps}")
    inp = shared_inputs(cmds, c0.dt, lay.period, dt_)
    t_build = _time.perf_counter() - t0
    n_seeds = seeds.shape[1]
    chunk = chunk or n_seeds
    parts = []
    t_run = 0.0
    kw = dict(lay=lay, omega=tuple(float(w) for w in omega), dt=c0.dt, bound=c0.bound,
              kappa=clip_variance(c0.clip), clip=c0.clip, records=records)
    if cache_dir is not None:
        import os

        os.makedirs(cache_dir, exist_ok=True)
    n_cached = 0
    for i0 in range(0, n_seeds, chunk):
        path = None
        if cache_dir is not None:
            import os

            path = os.path.join(str(cache_dir), f"chunk_{i0:07d}_{_chunk_key(configs, seeds[:, i0:i0 + chunk], omega, dtype, records)}.npz")
            if os.path.exists(path):
                z = np.load(path)
                red = Reductions(*(z[f] for f in Reductions._fields))
                outs = z["outs"] if records else None
                parts.append((red, outs))
                n_cached += 1
                if progress:
                    progress(min(i0 + chunk, n_seeds), n_seeds)
                continue
        keys = jnp.stack([seed_keys(s[i0:i0 + chunk], lay.hold_channels) for s in seeds])
        t1 = _time.perf_counter()
        red, outs = rollout(sys, keys, inp, **kw)
        red = jax.tree_util.tree_map(np.asarray, red)
        outs = None if outs is None else np.asarray(outs)
        t_run += _time.perf_counter() - t1
        if path is not None:
            extra = {"outs": outs} if records else {}
            _save_atomic(path, **red._asdict(), **extra)
        parts.append((red, outs))
        if progress:
            progress(min(i0 + chunk, n_seeds), n_seeds)
    cat = lambda f: np.concatenate([getattr(p[0], f) for p in parts], axis=1)
    dre, dim = cat("dft_re"), cat("dft_im")
    dft = dre + 1j * dim
    steps = cmds.time.size
    rec = None
    if records:
        o = np.concatenate([p[1] for p in parts], axis=2)[:, :steps]  # (cfg, steps, B, n_out)
        rec = {"time": cmds.time}
        for i, s in enumerate(OUT_SIGNALS):
            rec[s] = np.moveaxis(o[..., i], 1, 2)  # (cfg, B, steps)
        rec["held"] = np.moveaxis(o[..., len(OUT_SIGNALS):], 1, 2)  # (cfg, B, steps, n_hold)
    return RolloutResult(
        configs, seeds, np.asarray(omega), dft[:, :, :2], dft[:, :, 2:], np.sqrt(cat("sse") / steps),
        cat("maxerr"), cat("peak"), cat("env"), cat("alive"), cat("diverge_step"), rec, models, cmds,
        {"build_s": t_build, "run_s": t_run, "chunks_cached": n_cached},
    )

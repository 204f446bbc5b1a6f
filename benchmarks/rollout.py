"""Rollout benchmark (issue 6): the Table 3 multiaxis closed loop against its references.

    python benchmarks/rollout.py            # full: 1, 64, 1024, 8192 seeds, float64 and float32
    python benchmarks/rollout.py --quick    # CI smoke: a short run at 1024 seeds, float64

Times compile and run separately (``block_until_ready``, medians of ``--repeats``) for the
engine (``jaxfid.kernel.rollout.rollout``, the path ``simulate`` takes: seeds sharded over every
device, tiles), and in the same process

* the machine's GEMM rate: a large ``numpy`` matrix product of the same dtype (both cores);
* (a) the NumPy implementation of the same scan (``benchmarks/reference.py``: the
  package's step matrices, layout, holds and commands), batched over seeds, a Python loop
  over steps -- checked to give the same numbers on a short run; the ``numpy_ratio``
  baseline;
* (a') the package's readable JAX reference (``jaxfid.kernel.reference``: one step at a
  time, one ``lax.scan`` over steps, vmapped over seeds), the specification the engine is
  tested against -- the same check, and its speed (``jax_reference_ratio``);
* (b) the naive floor: ``scipy.signal.dlsim`` one seed at a time on the *linear part alone*
  (holds frozen, noise off, delays as shift registers; it cannot close the nonlinear loop).

Throughput is trajectory-steps per second (seeds x steps / run time, compile excluded);
the useful flop rate counts 2 x rows x columns of the unpadded fused step matrix of the
assembled system per trajectory-step (config 1: 49 x 47) and is reported as a fraction of
the GEMM rate (``roofline_fraction``).  The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time



def parse():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke test: one short run at 1024 seeds")
    ap.add_argument("--config", default="1", help="Table 3 configuration (default 1: large motion, all delays)")
    ap.add_argument("--seeds", default="1,64,1024,8192", help="seed counts")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--duration", type=float, default=None, help="run length, s (default: the configuration's, 60 s)")
    ap.add_argument("--durations", default="7.5,15,30,60", help="run lengths for the cost-vs-duration line (1024 seeds)")
    ap.add_argument("--numpy-duration", type=float, default=10.0, help="run length of the NumPy reference timing, s")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--devices", type=int, default=None, help="host devices (default: one per core)")
    ap.add_argument("--out", default=None, help="also write the results as JSON here")
    return ap.parse_args()


ARGS = parse()
from jaxfid.runtime import configure  # noqa: E402  (before jax's backend starts: host devices, XLA flags)

configure(devices=ARGS.devices if ARGS.devices is not None else (os.cpu_count() or 1))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxfid.config import METRIC_OMEGA, table3_config  # noqa: E402
from jaxfid.discrete import build_discrete, commands_for, stack_systems  # noqa: E402
from jaxfid.kernel.reference import rollout_reference  # noqa: E402
from jaxfid.kernel.rollout import kernel_static, rollout, seed_keys, shared_inputs  # noqa: E402
from jaxfid.kernel.sharding import put_seeds, seed_mesh  # noqa: E402
from jaxfid.studies.engine import seed_layout, simulate  # noqa: E402
# the sibling baseline module: this script's folder is on sys.path when it runs as a script
from reference import blas_threads, naive_dlsim, numpy_rollout, useful_flops  # noqa: E402


def gemm_rate(dtype: str, n: int, repeats: int) -> dict:
    """FLOP/s of a large numpy matrix product: on every core (BLAS threads), and one core's
    rate times the cores (on a shared machine the threaded product can stall on a busy
    core); ``rate`` is the larger, the roofline's denominator."""
    a = np.random.default_rng(0).random((n, n)).astype(dtype)
    b = np.random.default_rng(1).random((n, n)).astype(dtype)

    def med(k):
        a @ b
        ts = []
        for _ in range(max(3, k)):
            t = time.perf_counter()
            a @ b
            ts.append(time.perf_counter() - t)
        return 2 * n**3 / float(np.median(ts))

    cores = os.cpu_count() or 1
    threaded = med(repeats)
    with blas_threads(1):
        one = med(repeats)
    return {"threaded": threaded, "one_core_x_cores": one * cores, "rate": max(threaded, one * cores)}


class Engine:
    """The compiled rollout of one configuration for a seed count and run length."""

    def __init__(self, cfg, n_seeds: int, dtype: str):
        dt_ = jnp.dtype(dtype)
        md = build_discrete(cfg)
        lay, sys_ = stack_systems([md])
        self.sys = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt_) if np.asarray(a).dtype.kind == "f" else jnp.asarray(a), sys_)
        self.inp = shared_inputs(commands_for(cfg), cfg.dt, lay.period, dt_)
        mesh = seed_mesh()
        ndev = 1 if mesh is None else mesh.size
        tile, n_pad = seed_layout(n_seeds, ndev)
        seeds = np.arange(n_pad)
        self.keys = put_seeds(np.asarray(seed_keys(seeds, lay.hold_channels))[None], mesh)
        self.sets = jnp.zeros((1,), jnp.int32)
        self.static = kernel_static(lay, sys_, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip, tile=tile,
                                    mesh=mesh)
        self.steps, self.n_seeds, self.n_pad, self.tile, self.ndev = cfg.steps, n_seeds, n_pad, tile, ndev
        t = time.perf_counter()
        self.fn = rollout.lower(self.static, self.sys, self.keys, self.inp, self.sets).compile()
        self.compile_s = time.perf_counter() - t

    def run(self):
        return jax.block_until_ready(self.fn(self.sys, self.keys, self.inp, self.sets))

    def time(self, repeats: int) -> float:
        self.run()  # warm
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            self.run()
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))


_ENGINES = {}


def jax_reference(cfg, check_seeds, n_seeds: int, repeats: int) -> dict:
    """The per-step JAX reference (jaxfid.kernel.reference) on ``cfg``: its largest
    relative difference from the engine (``simulate``) on ``check_seeds``, and its
    compile and run time for ``n_seeds`` seeds (one device, no tiles: it is the spec, not
    an engine)."""
    md = build_discrete(cfg)
    lay, sys_ = stack_systems([md])
    sysj = jax.tree_util.tree_map(jnp.asarray, sys_)
    inp = shared_inputs(commands_for(cfg), cfg.dt, lay.period)
    st = kernel_static(lay, sys_, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip)
    keys = lambda s: seed_keys(s, lay.hold_channels)[None]
    red, _ = rollout_reference(st, sysj, keys(check_seeds), inp)
    got = simulate([cfg], check_seeds)
    F = len(METRIC_OMEGA)
    d = np.asarray(red.dft)[0]
    C, U = d[:, :2, :, 0] + 1j * d[:, :2, :, 1], d[:, 2:, :, 0] + 1j * d[:, 2:, :, 1]
    assert C.shape[-1] == F
    rel = lambda x, y: float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-300))
    agree = {"C": rel(got.C[0], C), "U": rel(got.U[0], U), "rms_err": rel(got.rms_err[0], np.sqrt(np.asarray(red.sse)[0] / cfg.steps)),
             "env": rel(got.env[0], np.asarray(red.env)[0]),
             "alive_equal": bool(np.array_equal(got.alive[0], np.asarray(red.alive)[0]))}
    kb = keys(np.arange(n_seeds))
    t = time.perf_counter()
    fn = rollout_reference.lower(st, sysj, kb, inp).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(fn(sysj, kb, inp))
    ts = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        jax.block_until_ready(fn(sysj, kb, inp))
        ts.append(time.perf_counter() - t)
    run_s = float(np.median(ts))
    return {"agreement": agree, "seeds": n_seeds, "steps": cfg.steps, "compile_s": compile_s, "run_s": run_s,
            "traj_steps_per_s": n_seeds * cfg.steps / run_s}


def engine(cfg, n_seeds: int, dtype: str) -> Engine:
    """One compiled engine per (run length, seeds, dtype), reused across sections."""
    key = (cfg.name, cfg.steps, n_seeds, dtype)
    if key not in _ENGINES:
        _ENGINES[key] = Engine(cfg, n_seeds, dtype)
    return _ENGINES[key]


def load() -> float:
    return os.getloadavg()[0]


def main():
    a = ARGS
    quick = a.quick
    seeds_list = [1024] if quick else [int(s) for s in a.seeds.split(",")]
    dtypes = ["float64"] if quick else a.dtypes.split(",")
    repeats = 1 if quick else a.repeats
    dur = 3.0 if quick else a.duration
    base = table3_config(a.config) if dur is None else table3_config(a.config, duration=dur)
    md = build_discrete(base)
    flops = useful_flops(md)
    load0 = load()
    print(f"jaxfid rollout benchmark: Table 3 configuration {a.config}, {base.steps} steps of {base.dt} s, "
          f"{jax.device_count()} {jax.default_backend()} device(s), load average {load0:.2f}; "
          f"useful flops per trajectory-step {flops} (unpadded step matrix {md.system().M.shape})", flush=True)
    res = {"config": a.config, "steps": base.steps, "devices": jax.device_count(), "backend": jax.default_backend(),
           "useful_flops_per_step": flops, "load_start": load0, "runs": []}
    gemm, res["gemm_flops"] = {}, {}
    for dt in dtypes:
        g = gemm_rate(dt, 1024 if quick else 3072, repeats)
        gemm[dt] = g["rate"]
        res["gemm_flops"][dt] = g
        print(f"GEMM rate ({dt}, numpy {1024 if quick else 3072}^3): {g['threaded'] / 1e9:.1f} GFLOP/s on every core, "
              f"{g['one_core_x_cores'] / 1e9:.1f} as one core x {os.cpu_count()}: roofline {gemm[dt] / 1e9:.1f} GFLOP/s",
              flush=True)

    # throughput against seeds
    print(f"\n{'dtype':8s} {'seeds':>6s} {'tile':>5s} {'compile s':>9s} {'run s':>8s} {'traj-steps/s':>13s} "
          f"{'useful GFLOP/s':>14s} {'roofline':>8s}", flush=True)
    by = {}
    for dt in dtypes:
        for B in seeds_list:
            e = engine(base, B, dt)
            t = e.time(repeats)
            tsps = B * e.steps / t
            row = {"dtype": dt, "seeds": B, "tile": e.tile, "compile_s": e.compile_s, "run_s": t,
                   "traj_steps_per_s": tsps, "useful_gflops": tsps * flops / 1e9,
                   "roofline_fraction": tsps * flops / gemm[dt]}
            res["runs"].append(row)
            by[(dt, B)] = row
            print(f"{dt:8s} {B:6d} {str(e.tile):>5s} {e.compile_s:9.2f} {t:8.3f} {tsps:13.3g} {row['useful_gflops']:14.1f} "
                  f"{row['roofline_fraction']:8.3f}", flush=True)

    # cost per trajectory against duration (1024 seeds, float64)
    durs = [1.5, 3.0] if quick else [float(d) for d in a.durations.split(",")]
    print(f"\ncost per trajectory against duration (1024 seeds, float64):\n{'duration s':>10s} {'steps':>6s} {'run s':>8s} {'us per trajectory':>18s} {'ns per traj-step':>17s}")
    cost = []
    for d in durs:
        e = engine(table3_config(a.config, duration=d), 1024, "float64")
        t = e.time(repeats)
        cost.append({"duration_s": d, "steps": e.steps, "run_s": t, "us_per_trajectory": t / 1024 * 1e6,
                     "ns_per_traj_step": t / (1024 * e.steps) * 1e9})
        print(f"{d:10.1f} {e.steps:6d} {t:8.3f} {cost[-1]['us_per_trajectory']:18.1f} {cost[-1]['ns_per_traj_step']:17.1f}", flush=True)
    st = np.array([c["steps"] for c in cost], float)
    us = np.array([c["us_per_trajectory"] for c in cost])
    slope, icpt = np.polyfit(st, us, 1)
    resid = us - (slope * st + icpt)
    r2 = 1 - np.sum(resid**2) / np.sum((us - us.mean()) ** 2) if len(us) > 2 else 1.0
    print(f"linear fit: {slope * 1e3:.1f} ns per step + {icpt:.1f} us per trajectory, R^2 = {r2:.4f}")
    res["cost_vs_duration"] = {"points": cost, "ns_per_step": slope * 1e3, "us_fixed": icpt, "r2": r2}

    # (a) the NumPy reference: same numbers, then its speed
    nd = 1.5 if quick else a.numpy_duration
    cfg_np = table3_config(a.config, duration=nd)
    md_np = build_discrete(cfg_np)
    chk = np.arange(16 if quick else 64)
    ref = numpy_rollout(md_np, chk)
    got = simulate([cfg_np], chk)
    rel = lambda x, y: float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-300))
    agree = {"C": rel(got.C[0], ref["C"]), "U": rel(got.U[0], ref["U"]), "rms_err": rel(got.rms_err[0], ref["rms_err"]),
             "env": rel(got.env[0], ref["env"]), "alive_equal": bool(np.array_equal(got.alive[0], ref["alive"]))}
    print(f"\nNumPy reference vs engine ({chk.size} seeds, {nd} s): max relative difference "
          + ", ".join(f"{k} {v:.1e}" if isinstance(v, float) else f"{k} {v}" for k, v in agree.items()), flush=True)
    res["numpy_agreement"] = agree
    B_np = 1024
    seeds_np = np.arange(B_np)
    t_threads = {}
    for nt in sorted({1, os.cpu_count() or 1}):  # the faster of one BLAS thread and all (noise drawn in both)
        with blas_threads(nt):
            t = time.perf_counter()
            numpy_rollout(md_np, seeds_np)
            t_threads[nt] = time.perf_counter() - t
    t_np = min(t_threads.values())
    np_tsps = B_np * cfg_np.steps / t_np
    e = engine(cfg_np, B_np, "float64")
    t_jx = e.time(repeats)
    jx_tsps = B_np * cfg_np.steps / t_jx
    numpy_ratio = jx_tsps / np_tsps
    print(f"NumPy reference ({B_np} seeds, {cfg_np.steps} steps, float64; s by BLAS threads: "
          + ", ".join(f"{k}: {v:.2f}" for k, v in t_threads.items()) + f"): {t_np:.2f} s, {np_tsps:.3g} traj-steps/s; "
          f"engine on the same run {t_jx:.3f} s, {jx_tsps:.3g}: numpy_ratio {numpy_ratio:.1f}", flush=True)
    res["numpy"] = {"seeds": B_np, "steps": cfg_np.steps, "seconds": t_np, "seconds_by_blas_threads": t_threads,
                    "traj_steps_per_s": np_tsps,
                    "engine_traj_steps_per_s": jx_tsps, "ratio": numpy_ratio}

    # (a') the readable JAX reference (jaxfid.kernel.reference): same numbers, then its speed
    jr = jax_reference(cfg_np, chk, 64 if quick else 256, repeats)
    jr["ratio"] = jx_tsps / jr["traj_steps_per_s"]
    print(f"JAX reference vs engine ({chk.size} seeds, {nd} s): max relative difference "
          + ", ".join(f"{k} {v:.1e}" if isinstance(v, float) else f"{k} {v}" for k, v in jr["agreement"].items())
          + f"; its speed ({jr['seeds']} seeds, {cfg_np.steps} steps, float64): compile {jr['compile_s']:.2f} s, run "
          f"{jr['run_s']:.2f} s, {jr['traj_steps_per_s']:.3g} traj-steps/s; engine / reference {jr['ratio']:.1f}",
          flush=True)
    res["jax_reference"] = jr

    # (b) the naive floor
    nv = naive_dlsim(md, 1 if quick else 2)
    nv_steps = base.steps
    nv_tsps = nv_steps / nv["seconds_per_seed"]
    head = ("float64", 1024) if ("float64", 1024) in by else next(iter(by))
    naive_ratio = by[head]["traj_steps_per_s"] / nv_tsps
    print(f"naive floor: scipy.signal.dlsim, one seed at a time, linear part alone ({nv['states']} states with the "
          f"delay registers; holds frozen, no noise): {nv['seconds_per_seed']:.3f} s per seed, {nv_tsps:.3g} traj-steps/s; "
          f"naive_ratio {naive_ratio:.0f}", flush=True)
    res["naive"] = {"states": nv["states"], "seconds_per_seed": nv["seconds_per_seed"], "traj_steps_per_s": nv_tsps,
                    "ratio": naive_ratio}
    res["load_end"] = load()
    line = {"traj_steps_per_s": by[head]["traj_steps_per_s"], "numpy_ratio": numpy_ratio, "naive_ratio": naive_ratio,
            "roofline_fraction": by[head]["roofline_fraction"], "jax_reference_ratio": jr["ratio"],
            "dtype": head[0], "seeds": head[1],
            "devices": jax.device_count(), "gemm_gflops": gemm[head[0]] / 1e9, "load": max(load0, res["load_end"]),
            "quick": bool(quick)}
    if ("float32", 1024) in by:
        line["traj_steps_per_s_float32"] = by[("float32", 1024)]["traj_steps_per_s"]
        line["roofline_fraction_float32"] = by[("float32", 1024)]["roofline_fraction"]
    if a.out:
        with open(a.out, "w") as f:
            json.dump({**res, "summary": line}, f, indent=1, default=float)
    print(json.dumps(line, default=float))


if __name__ == "__main__":
    main()

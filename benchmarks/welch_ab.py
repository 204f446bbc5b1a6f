"""Cost of the streamed Welch spectra (issue 13): the kernel with them off and on, in one process.

    python benchmarks/welch_ab.py                      # config 1, 1024 seeds, 30 s, 5 repetitions
    python benchmarks/welch_ab.py --duration 60 --repeats 3

Both executables are compiled first; then the runs alternate off, on, off, on, ... (so that
a change in the machine's load hits both alike) and each side's median is reported as
trajectory-steps per second (seeds x steps / run time, compile excluded), with every run's
time; on a shared machine also the slowdown of the fastest runs, the median ratio of the
back-to-back pairs and the slowdown in process CPU time (the work done, less sensitive to
other processes than wall time).  The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def parse():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="1")
    ap.add_argument("--seeds", type=int, default=1024)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--segment", type=float, default=10.0, help="welch_segment, s")
    ap.add_argument("--window", default="hann")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--devices", type=int, default=None, help="host devices (default: one per core)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    return ap.parse_args()


def main():
    a = parse()
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from jaxfid.runtime import configure

    configure(devices=a.devices)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxfid.config import METRIC_OMEGA, WelchOptions, table3_config
    from jaxfid.discrete import prepare
    from jaxfid.kernel.rollout import kernel_static, rollout, seed_keys, shared_inputs
    from jaxfid.kernel.sharding import put_seeds, seed_mesh
    from jaxfid.studies.engine import kernel_welch, seed_layout

    cfg = table3_config(a.config, duration=a.duration)
    dt_ = jnp.float32 if a.dtype == "float32" else jnp.float64
    prob = prepare([cfg])
    sys_ = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dt_) if np.asarray(x).dtype.kind == "f" else jnp.asarray(x),
                                  prob.system)
    inp = shared_inputs(prob.commands, cfg.dt, prob.layout.period, dt_)
    mesh = seed_mesh(None)
    ndev = 1 if mesh is None else mesh.size
    tile, n_pad = seed_layout(a.seeds, ndev)
    keys = put_seeds(np.asarray(seed_keys(np.arange(n_pad), prob.layout.hold_channels))[None], mesh)
    sets = jnp.zeros(1, jnp.int32)
    wsp = kernel_welch(WelchOptions(a.segment, a.window), cfg)
    statics = {}
    compile_s = {}
    for name, w in (("off", None), ("on", wsp)):
        st = kernel_static(prob.layout, prob.system, omega=METRIC_OMEGA, dt=cfg.dt, bound=cfg.bound, clip=cfg.clip,
                           tile=tile, mesh=mesh, welch=w)
        t0 = time.perf_counter()
        jax.block_until_ready(rollout(st, sys_, keys, inp, sets))
        compile_s[name] = time.perf_counter() - t0
        statics[name] = st
    runs = {"off": [], "on": []}
    cpu = {"off": [], "on": []}
    for _ in range(a.repeats):
        for name in ("off", "on"):
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(rollout(statics[name], sys_, keys, inp, sets))
            runs[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    work = n_pad * cfg.steps
    med = {k: float(np.median(v)) for k, v in runs.items()}
    cmed = {k: float(np.median(v)) for k, v in cpu.items()}
    res = {
        "config": a.config, "seeds": n_pad, "steps": cfg.steps, "duration_s": a.duration, "dtype": a.dtype,
        "devices": ndev, "tile": tile, "welch": {"segment_s": a.segment, "window": a.window, "n_bins": wsp.n_bins,
                                                  "n_segments": wsp.n_segments},
        "traj_steps_per_s_off": work / med["off"], "traj_steps_per_s_on": work / med["on"],
        "slowdown": med["on"] / med["off"] - 1.0,
        "slowdown_min": min(runs["on"]) / min(runs["off"]) - 1.0,
        "slowdown_paired_median": float(np.median(np.array(runs["on"]) / np.array(runs["off"]))) - 1.0,
        "cpu_slowdown": cmed["on"] / cmed["off"] - 1.0,
        "traj_steps_per_cpu_s_off": work / cmed["off"], "traj_steps_per_cpu_s_on": work / cmed["on"],
        "run_s": runs, "cpu_s": cpu, "first_call_s": compile_s,
        "load_average": os.getloadavg(), "cpus": os.cpu_count(), "backend": jax.default_backend(),
    }
    print(f"traj_steps_per_s off {res['traj_steps_per_s_off']:.4g}  on {res['traj_steps_per_s_on']:.4g}  "
          f"slowdown {100 * res['slowdown']:+.1f}% (of the fastest runs {100 * res['slowdown_min']:+.1f}%, "
          f"median of the back-to-back pairs {100 * res['slowdown_paired_median']:+.1f}%, in process CPU time "
          f"{100 * res['cpu_slowdown']:+.1f}%)  (median of {a.repeats}, {n_pad} seeds x {cfg.steps} steps, "
          f"load average {res['load_average'][0]:.1f} on {res['cpus']} cores)")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
    print(json.dumps(res))


if __name__ == "__main__":
    main()

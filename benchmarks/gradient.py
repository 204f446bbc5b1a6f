"""Gradient benchmark (issue 16 item 1): the cost of one gradient of the fidelity metric in
units of one forward evaluation, forward and reverse mode, and peak memory.

    python benchmarks/gradient.py             # configuration 2, 256 seeds, 60 s, every continuous parameter
    python benchmarks/gradient.py --quick     # CI smoke: 4 seeds, 12 s runs, five parameters, one process, one device

Each mode runs in a fresh process (``--child value|forward|reverse``) so that each reports
its own peak resident memory (``VmHWM`` of ``/proc/self/status``, as tests/test_memory.py
does; it includes the problem's build and the nominal's numpy run, the same in every
mode).  Per mode: the first call (compile and run) and the median of ``--repeats`` further
calls (run only).  ``value``: one forward evaluation of the metric (the jitted system, the
kernel, the jnp metric).  ``forward``: the jvps of every parameter, batched (``vmap`` over
the tangents, the primal once).  ``reverse``: one vjp with the scan checkpointed per DFT
block.  Ratios: the gradient's run time over the value's, each timed call of a gradient
mode against a value call just before it in the same process (median of the pairs; the
ratio against the value process's own run is printed too).  Peak memory of a gradient
mode is read before its process compiles the value.  The last line of output is one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.abspath(__file__)


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke: 4 seeds, 12 s runs, five parameters, one process, one device")
    ap.add_argument("--seeds", type=int, default=256)
    ap.add_argument("--config", default="2", help="Table 3 configuration (default 2: small motion)")
    ap.add_argument("--duration", type=float, default=None, help="run length, s (default the configuration's 60 s)")
    ap.add_argument("--params", default=None, help="comma-separated parameters (default: every continuous one)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls after the first, per mode")
    ap.add_argument("--devices", type=int, default=None, help="host devices (default: one per core)")
    ap.add_argument("--child", choices=("value", "forward", "reverse"), default=None, help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def vmhwm_mb() -> float:
    try:
        return [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")][0] / 1024.0
    except (OSError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _problem(a):
    import warnings

    from jaxfid.config import table3_config
    from jaxfid.kernel.parametric import parameter_names
    from jaxfid.studies.gradient import GradientProblem

    kw = {} if a.duration is None else {"duration": a.duration}
    cfg = table3_config(a.config, **kw)
    names = a.params.split(",") if a.params else list(parameter_names(cfg))
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # short runs: the metric's resolution warning
        p = GradientProblem(cfg, a.seeds, devices=a.devices, remat=True)
    return p, names, time.perf_counter() - t


def _time_mode(p, names, mode: str, repeats: int) -> dict:
    """The mode's first call and ``repeats`` timed calls; for a gradient mode, each timed
    call beside a timed value call in the same process (interleaved), so that its ratio
    to one evaluation is taken under the same load (the VM's load moves by 4x within
    minutes: ratios of runs in different processes move with it)."""
    import numpy as np

    call = {"value": lambda: p.value(), "forward": lambda: p.forward(names), "reverse": lambda: p.reverse(names)}[mode]
    t = time.perf_counter()
    r = call()
    first = time.perf_counter() - t
    peak = vmhwm_mb()  # before the value's program is compiled in this process
    if mode != "value":
        p.value()  # compiled now, not timed
    ts, tv = [], []
    for _ in range(max(1, repeats)):
        if mode != "value":
            t = time.perf_counter()
            p.value()
            tv.append(time.perf_counter() - t)
        t = time.perf_counter()
        r = call()
        ts.append(time.perf_counter() - t)
    out = {"mode": mode, "first_s": first, "run_s": float(np.median(ts)), "runs_s": ts, "value": r.value,
           "grad": r.grad, "peak_rss_mb": peak if mode != "value" else vmhwm_mb()}
    if tv:
        out.update(value_runs_s=tv, same_process_ratio=float(np.median(np.asarray(ts) / np.asarray(tv))))
    return out


def child(a) -> int:
    from jaxfid.runtime import configure

    configure(devices=a.devices if a.devices is not None else (os.cpu_count() or 1))
    p, names, build = _problem(a)
    out = _time_mode(p, names, a.child, a.repeats)
    out.update(build_s=build, devices=p.devices, params=names)
    print(json.dumps(out, default=float))
    return 0


def main(argv=None) -> int:
    a = parse(argv)
    if a.child:
        return child(a)
    if a.quick:  # tests/test_gradient.py's problem (its programs come from the compilation cache in CI)
        a.seeds, a.duration, a.repeats = 4, 12.0, 1
        a.devices = 1 if a.devices is None else a.devices
        a.params = a.params or "motion_gain_vertical,motion_break_roll,motion_zeta_lateral,dvar_phi_e,w_f"
    load0 = os.getloadavg()[0]
    res = {}
    if a.quick:  # one process: the peak is the running high-water mark after each mode
        from jaxfid.runtime import configure

        configure(devices=a.devices if a.devices is not None else (os.cpu_count() or 1))
        p, names, build = _problem(a)
        for m in ("value", "forward", "reverse"):
            res[m] = _time_mode(p, names, m, a.repeats)
            res[m].update(build_s=build, devices=p.devices, params=names)
    else:
        for m in ("value", "forward", "reverse"):
            argv_c = [sys.executable, HERE, "--child", m, "--seeds", str(a.seeds), "--config", a.config,
                      "--repeats", str(a.repeats)]
            argv_c += [] if a.duration is None else ["--duration", str(a.duration)]
            argv_c += [] if a.params is None else ["--params", a.params]
            argv_c += [] if a.devices is None else ["--devices", str(a.devices)]
            pr = subprocess.run(argv_c, capture_output=True, text=True)
            if pr.returncode:
                print(pr.stderr[-3000:], file=sys.stderr)
                return pr.returncode
            res[m] = json.loads(pr.stdout.strip().splitlines()[-1])
    v, f, r = res["value"], res["forward"], res["reverse"]
    k = len(f["params"])
    worst = max(abs(f["grad"][n] - r["grad"][n]) / max(abs(f["grad"][n]), 1e-300) for n in f["params"])
    fr, rr = f["run_s"] / v["run_s"], r["run_s"] / v["run_s"]
    fs, rs = f.get("same_process_ratio", fr), r.get("same_process_ratio", rr)
    print(f"configuration {a.config}, {a.seeds} seeds, {a.duration or 60.0:g} s, {k} parameters, {v['devices']} "
          f"device(s), load average {load0:.2f} -> {os.getloadavg()[0]:.2f}", file=sys.stderr)
    for m in ("value", "forward", "reverse"):
        x = res[m]
        print(f"  {m:8s} first call {x['first_s']:7.2f} s, run {x['run_s']:7.3f} s, peak RSS {x['peak_rss_mb']:6.0f} MB",
              file=sys.stderr)
    print(f"  one gradient = {fs:.2f} forward evaluations in forward mode ({fs / k:.2f} per parameter), {rs:.2f} in "
          f"reverse mode (each against value runs interleaved with it in its process; against the value process: "
          f"{fr:.2f}, {rr:.2f}); forward vs reverse: largest relative difference {worst:.1e}", file=sys.stderr)
    line = {"forward_ratio": fs, "reverse_ratio": rs, "forward_ratio_per_param": fs / k, "params": k,
            "forward_ratio_value_process": fr, "reverse_ratio_value_process": rr,
            "value_s": v["run_s"], "forward_s": f["run_s"], "reverse_s": r["run_s"],
            "value_first_s": v["first_s"], "forward_first_s": f["first_s"], "reverse_first_s": r["first_s"],
            "peak_rss_mb_value": v["peak_rss_mb"], "peak_rss_mb_forward": f["peak_rss_mb"],
            "peak_rss_mb_reverse": r["peak_rss_mb"], "forward_reverse_rel_diff": worst, "seeds": a.seeds,
            "duration_s": a.duration or 60.0, "config": a.config, "devices": v["devices"],
            "load": max(load0, os.getloadavg()[0]), "quick": bool(a.quick)}
    print(json.dumps(line, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

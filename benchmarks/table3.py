"""Table 3 job benchmark (issue 6): the whole ``jaxfid reproduce`` at 1000 seeds per configuration.

    python benchmarks/table3.py            # 1000 seeds, the reproduce command (figures off)
    python benchmarks/table3.py --quick    # CI smoke: 16 seeds, 5 s runs

Runs ``jaxfid reproduce --seeds N --no-figures`` in this process on a fresh output folder
(no cached chunks): 14 configurations and the independent nominal ensemble, the metric,
both stability verdicts and the files.  Reports the wall time including compilation, the
compile time alone (jax's own trace, lowering and backend-compile durations), and the
process's peak resident memory.  The job's modules are imported before the timer starts
(``import_s``, reported apart), as the eager CLI of the previous main (5e2408d) was when
this benchmark imported it, so the two time the same work.  The persistent compilation
cache is used as configured (``JAXFID_CACHE_DIR=off`` for a cold compile on every run).
The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time


def parse():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke test: 16 seeds, 5 s runs")
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--devices", type=int, default=None, help="host devices (default: one per core)")
    ap.add_argument("--figures", action="store_true", help="include the figures (off by default)")
    ap.add_argument("--no-metric-paper", action="store_true", help="leave out metric_paper (its Welch spectra)")
    ap.add_argument("--duration", type=float, default=None,
                    help="run length, s (default the configurations' 60 s; memory does not depend on it)")
    return ap.parse_args()


def main():
    a = parse()
    from jaxfid.runtime import compile_seconds, configure

    configure(devices=a.devices if a.devices is not None else (os.cpu_count() or 1))  # before jax starts
    import jax

    from jaxfid.cli import main as cli

    t_imp = time.perf_counter()  # the job's modules, imported outside the timed region (as 5e2408d's eager
    import jaxfid.estimate.paper_metric  # noqa: F401   CLI did when this benchmark imported it): the lazy CLI
    import jaxfid.estimate.stability  # noqa: F401      (issue 27 item 1) imports them on the first call, and
    import jaxfid.studies.engine  # noqa: F401          an A/B against the old main would count their 1.5-2.5 s
    import jaxfid.studies.table3  # noqa: F401          (control, scipy.signal) against this one only
    import_s = time.perf_counter() - t_imp
    load0 = os.getloadavg()[0]
    c0 = compile_seconds()
    out = tempfile.mkdtemp(prefix="jaxfid_bench_t3_")
    t = time.perf_counter()
    if a.quick:
        from jaxfid.studies.table3 import reproduce

        seeds = 16
        reproduce(out, seeds, dtype=a.dtype, duration=5.0)
        rc = 0
    else:
        seeds = a.seeds
        argv = ["reproduce", "--seeds", str(seeds), "--dtype", a.dtype, "--out", out]
        argv += [] if a.duration is None else ["--duration", str(a.duration)]
        rc = cli(argv + ([] if a.figures else ["--no-figures"]) + (["--no-metric-paper"] if a.no_metric_paper else []))
    wall = time.perf_counter() - t
    compile_s = compile_seconds() - c0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    with open(os.path.join(out, "table3.json")) as f:
        timing = json.load(f)["timing"]
    print(f"table 3 job: {seeds} seeds per configuration, {a.dtype}, {jax.device_count()} {jax.default_backend()} "
          f"device(s); wall {wall:.1f} s (compile {compile_s:.1f} s, simulate {timing.get('wall_s', float('nan')):.1f} s), "
          f"peak RSS {peak:.0f} MB (imports before the timer {import_s:.1f} s), load average {load0:.2f} -> {os.getloadavg()[0]:.2f}; exit {rc}", file=sys.stderr)
    line = {"wall_s": wall, "compile_s": compile_s, "peak_rss_mb": peak, "seeds": seeds, "dtype": a.dtype,
            "devices": jax.device_count(), "simulate_s": timing.get("wall_s"),
            "chunks": timing.get("chunks_computed"), "duration_s": a.duration,
            "import_s": import_s, "load": max(load0, os.getloadavg()[0]), "quick": bool(a.quick), "metric_paper": not a.no_metric_paper}
    print(json.dumps(line, default=float))
    return rc


if __name__ == "__main__":
    sys.exit(main())

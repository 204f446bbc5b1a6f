"""Where reverse mode's time goes (issue 16, brief H9 task A): one process, one problem;
the value, the full vjp (forward + backward), the kernel's vjp alone (the system arrays as
the input), the parametric build's vjp alone.  Times: the median of --repeats calls after
a first (compile) call.

    python experiments/reverse_cost.py --seeds 64 --devices 1 --what value,reverse,kernel,system
"""
import argparse
import os
import sys
import time

ap = argparse.ArgumentParser()
ap.add_argument("--seeds", type=int, default=64)
ap.add_argument("--devices", type=int, default=1)
ap.add_argument("--duration", type=float, default=None)
ap.add_argument("--repeats", type=int, default=2)
ap.add_argument("--what", default="value,reverse,kernel,system")
ap.add_argument("--params", default=None)
ap.add_argument("--no-remat", action="store_true")
ap.add_argument("--hlo", default=None, help="write the kernel vjp's optimised HLO here")
a = ap.parse_args()

from jaxfid.runtime import configure  # noqa: E402

configure(devices=a.devices)
import warnings  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxfid.config import table3_config  # noqa: E402
from jaxfid.kernel.parametric import parameter_names  # noqa: E402
from jaxfid.studies.gradient import GradientProblem  # noqa: E402

kw = {} if a.duration is None else {"duration": a.duration}
cfg = table3_config("2", **kw)
names = tuple(a.params.split(",") if a.params else parameter_names(cfg))
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    p = GradientProblem(cfg, a.seeds, devices=a.devices, remat=not a.no_remat)
x = jnp.asarray(p._theta(names, None))


FNS = {}


def timeit(label, fn):
    """Compile (first call) now; the timed calls come later, interleaved (rounds)."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    FNS[label] = (fn, time.perf_counter() - t, [])
    return label


f = p._f(names)
res = {}
what = a.what.split(",")
if "value" in what:
    fv = jax.jit(lambda x: f(x)[0])
    timeit("value (system + kernel)", lambda: fv(x))
if "reverse" in what or "fwdpass" in what:
    fwd = jax.jit(lambda x: jax.vjp(f, x, has_aux=True))
    bwd = jax.jit(lambda vf, g: vf(g))
    out, vf, _ = fwd(x)
    g = jax.tree_util.tree_map(jnp.ones_like, out)
    if "fwdpass" in what:
        timeit("vjp forward pass", lambda: fwd(x)[0])
    timeit("vjp fwd + bwd (as reverse())", lambda: bwd(fwd(x)[1], g))
sys0 = p._sysf({k: np.float64(v) for k, v in p.ps.values.items()})
fl = lambda s: (s.M, s.Mh, s.dvar)
n = p._n


def kern(M, Mh, dv):
    s = sys0._replace(M=M, Mh=Mh, dvar=dv)
    red, _ = p._rollout(p._static, s, p._keys, p._inp, p._sets)
    return red.dft[0, :n]


if "kernel" in what:
    kv = jax.jit(kern)
    timeit("kernel value", lambda: kv(*fl(sys0)))
    kg = jax.jit(lambda M, Mh, dv, g: jax.vjp(kern, M, Mh, dv)[1](g))
    g0 = jnp.ones_like(kv(*fl(sys0)))
    timeit("kernel vjp (M, Mh, dvar)", lambda: kg(*fl(sys0), g0))
    if a.hlo:
        txt = kg.lower(*fl(sys0), g0).compile().as_text()
        open(a.hlo, "w").write(txt)
    kgM = jax.jit(lambda M, Mh, dv, g: jax.vjp(lambda M, Mh: kern(M, Mh, dv), M, Mh)[1](g))
    timeit("kernel vjp (M, Mh only)", lambda: kgM(*fl(sys0), g0))
if "system" in what:
    sf = lambda x: p.ps.system({k: x[i] for i, k in enumerate(names)})
    sg = jax.jit(lambda x: jax.vjp(sf, x)[1](jax.tree_util.tree_map(jnp.ones_like, sf(x))))
    timeit("system vjp alone", lambda: sg(x))
for _ in range(a.repeats):  # interleaved rounds: each call's time beside the others' under the same load
    for label, (fn, first, ts) in FNS.items():
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
for label, (fn, first, ts) in FNS.items():
    print(f"{label:28s} first {first:7.2f} s  run (median) {np.median(ts):7.3f} s  {['%.3f' % v for v in ts]}")
print(f"load average {os.getloadavg()}")
med = {k: float(np.median(v[2])) for k, v in FNS.items()}
base = med.get("value (system + kernel)") or med.get("kernel value")
print({k: round(v / base, 2) for k, v in med.items()})

"""Scatter of the metric's gradient over disjoint seed sets (issue 16, "What it must show").

    python experiments/gradient_scatter.py [--config 2] [--sets 4] [--per-set 16] [--duration 60]

One forward-mode run on sets x per-set seeds gives every seed's tangents of the DFTs
(``jax.jvp``, batched over the parameters); each disjoint set's metric and gradient then
follow from its own records alone, exactly as a run on that set would give them (seeds are
independent: common random numbers per seed), against the nominal's ensemble HQSF on the
same set (the nominal's per-seed DFTs from the numpy path).  Prints, per parameter, the
gradient on each set, their mean and standard deviation, and the gradient on all the
seeds together; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from dataclasses import replace


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="2")
    ap.add_argument("--sets", type=int, default=4)
    ap.add_argument("--per-set", type=int, default=16)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--params", default=None)
    a = ap.parse_args(argv)
    from jaxfid.runtime import configure

    configure()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxfid.config import table3_config
    from jaxfid.estimate.hqsf import ensemble_hqsf
    from jaxfid.estimate.metric_jax import ensemble_metric_jnp
    from jaxfid.kernel.parametric import parameter_names
    from jaxfid.studies.engine import simulate
    from jaxfid.studies.gradient import GradientProblem

    cfg = table3_config(a.config, duration=a.duration)
    names = a.params.split(",") if a.params else list(parameter_names(cfg))
    n = a.sets * a.per_set
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = GradientProblem(cfg, n)
    x = jnp.asarray([p.ps.values[k] for k in names])
    out, dout, (alive, env) = p._tangents(tuple(names), x, jnp.eye(len(names)))
    ok, _ = p._mask(alive, env)
    rn = simulate([replace(p.nominal, name="nominal")], p.seeds)
    res = {}
    for label, idx in [(f"set{j}", np.arange(j * a.per_set, (j + 1) * a.per_set)) for j in range(a.sets)] + \
                      [("all", np.arange(n))]:
        Hn = ensemble_hqsf(rn.C[0, idx], rn.U[0, idx], weights=rn.alive[0, idx], axis=0)
        d = out[0][idx]
        w = ok[idx]
        m = lambda dd: ensemble_metric_jnp(dd, w, Hn, p.omega, p.band, average=p.average)[0]
        v, g = jax.value_and_grad(m)(d)
        res[label] = {"value": float(v), "grad": {k: float(jnp.sum(g * dout[0][i][idx])) for i, k in enumerate(names)},
                      "seeds": [int(p.seeds[idx[0]]), int(p.seeds[idx[-1]])]}
    sets = [res[f"set{j}"] for j in range(a.sets)]
    print(f"configuration {a.config}, {a.duration:g} s, {a.sets} disjoint sets of {a.per_set} seeds; metric per set "
          f"{[round(s['value'], 4) for s in sets]}, all {res['all']['value']:.4f}", file=sys.stderr)
    print(f"{'parameter':24s} " + " ".join(f"{'set' + str(j):>11s}" for j in range(a.sets)) +
          f" {'mean':>11s} {'sd':>10s} {'all':>11s}", file=sys.stderr)
    summary = {}
    for k in names:
        gs = np.array([s["grad"][k] for s in sets])
        summary[k] = {"per_set": gs.tolist(), "mean": float(gs.mean()), "sd": float(gs.std(ddof=1)),
                      "all": res["all"]["grad"][k]}
        print(f"{k:24s} " + " ".join(f"{g:+11.4e}" for g in gs) + f" {gs.mean():+11.4e} {gs.std(ddof=1):10.3e} "
              f"{res['all']['grad'][k]:+11.4e}", file=sys.stderr)
    print(json.dumps({"config": a.config, "duration_s": a.duration, "sets": a.sets, "per_set": a.per_set,
                      "values": [s["value"] for s in sets], "value_all": res["all"]["value"], "grad": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

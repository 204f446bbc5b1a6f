"""``metric_paper`` for every Table 3 configuration, before it is wired into ``jaxfid reproduce``
(issue 13): a cross-check of the columns the Table 3 job will get.

    python experiments/metric_paper_table3.py         # 128 seeds (Table 3's default)

Same runs as ``jaxfid reproduce`` (the built-in Table 3 study) (configurations on seeds 0..N-1, the
independent nominal on seeds + 10**6), with the Welch spectra on (default 10 s Hann), the
records used chosen as there (alive and not flagged by the simulated verdict); prints
``metric_paper`` with its 5-95% band, the bootstrap interval, seeds used, the floor and
the paper's value, then MAE, Spearman and Pearson over the stable configurations.
"""
import sys
import os

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np, scipy.stats, time
from jaxfid.runtime import configure
configure()
from jaxfid.config import TABLE3, PAPER_METRIC, table3_config
from jaxfid.studies.engine import simulate
from jaxfid.estimate.paper_metric import metric_paper_from_result
from jaxfid.estimate.stability import simulated_verdict, linear_verdict, combined_status
S = int(sys.argv[1]) if len(sys.argv) > 1 else 128
names = list(TABLE3)
cfgs = [table3_config(n) for n in names] + [table3_config("nominal", name="nominal_B")]
seeds = [np.arange(S)] * len(names) + [np.arange(S) + 10**6]
t0 = time.time()
r = simulate(cfgs, seeds, welch=True)
print("sim", time.time() - t0)
iB = len(names)
vals = []
print("cfg  status   metric_paper [p05, p95]  CI  seeds floor  paper")
for i, n in enumerate(names):
    sv = simulated_verdict(r.alive[i], r.env[i], cfgs[i])
    ok = r.alive[i] & ~sv["diverged"]
    st = combined_status(linear_verdict(r.models[i])["stable"], sv["unstable_fraction"])
    m = metric_paper_from_result(r, i, 0, iB, alive=ok)
    if m["metric_paper"] is None:
        print(f"{n:8s} {st:9s} (no usable seed: {m['metric_paper_seeds']})  paper {PAPER_METRIC[n]}"); continue
    print(f"{n:8s} {st:9s} {m['metric_paper']:.3f} [{m['metric_paper_p05']:.3f}, {m['metric_paper_p95']:.3f}] "
          f"[{m['metric_paper_ci_low']:.3f}, {m['metric_paper_ci_high']:.3f}] {m['metric_paper_seeds']} {m['metric_paper_floor']:.3f} {PAPER_METRIC[n]}")
    if st == "stable" and n != "nominal":
        vals.append((m["metric_paper"], PAPER_METRIC[n], m["metric_paper_p05"] <= PAPER_METRIC[n] <= m["metric_paper_p95"]))
v = np.array([x[0] for x in vals]); p = np.array([x[1] for x in vals])
print("MAE %.3f Spearman %.2f Pearson %.2f inside %d/%d" % (np.mean(np.abs(v - p)), scipy.stats.spearmanr(v, p)[0], scipy.stats.pearsonr(v, p)[0], sum(x[2] for x in vals), len(vals)))

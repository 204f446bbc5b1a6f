"""Sensitivity of ``metric_paper`` to its reconstructed settings, and how well it lands on the
paper's Table 3 (issue 13), in sample and out of sample.

    python experiments/estimator_study.py                 # 32 seeds, writes results/estimator_study.*
    python experiments/estimator_study.py --seeds 16 --segments 10

For each Welch segment (5, 7.5, 10, 12.5, 15, 20 s) and window (Hann, rectangular) one run
of the nominal, the 10 stable Table 3 configurations and the independent nominal ensemble
(seeds + 10**6) through ``jaxfid.studies.engine.simulate`` with the streamed Welch spectra;
then, for each pairing (paired, independent), ``metric_paper`` per configuration and its
mean absolute error, Spearman and Pearson correlation against the paper's column
(``jaxfid.config.PAPER_METRIC``), how many paper values fall inside the 5-95% band of the
per-seed values, the dvar effect (configuration 3 minus 1; the paper: +0.07) and the floor.
The ensemble ``metric`` and the per-record ``metric_mean`` of the same runs are the
baselines.  Leave-one-out: for each configuration, the variant (segment, window, pairing)
with the least MAE on the other nine predicts it; the out-of-sample MAE is the mean of
those ten errors.

Writes ``results/estimator_study.csv`` (one row per variant), ``..._values.csv`` (per
variant and configuration), ``..._loo.csv`` and ``estimator_study.md`` (the tables of
``docs/model.md``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))


def parse():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=32)
    ap.add_argument("--segments", default="5,7.5,10,12.5,15,20", help="welch_segment values, s")
    ap.add_argument("--windows", default="hann,boxcar")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(HERE), "results"))
    return ap.parse_args()


def main():
    a = parse()
    from jaxfid.runtime import configure

    configure()
    import numpy as np
    import scipy.stats

    from jaxfid.config import PAIRINGS, PAPER_METRIC, TABLE3, WelchOptions, table3_config
    from jaxfid.estimate.metric import ensemble_metric, per_record_metric
    from jaxfid.estimate.paper_metric import metric_paper_from_result
    from jaxfid.estimate.stability import simulated_verdict
    from jaxfid.studies.engine import simulate

    names = [n for n in TABLE3 if n != "nominal" and PAPER_METRIC[n] is not None]
    paper = np.array([PAPER_METRIC[n] for n in names])
    configs = [table3_config("nominal")] + [table3_config(n) for n in names] + [table3_config("nominal", name="nominal_B")]
    S = a.seeds
    seeds = [np.arange(S)] * (len(names) + 1) + [np.arange(S) + 10**6]
    iB = len(configs) - 1
    segs = [float(x) for x in a.segments.split(",")]
    wins = a.windows.split(",")
    os.makedirs(a.out, exist_ok=True)

    def scores(v):
        v = np.asarray(v, float)
        return {"mae": float(np.mean(np.abs(v - paper))), "spearman": float(scipy.stats.spearmanr(v, paper)[0]),
                "pearson": float(scipy.stats.pearsonr(v, paper)[0]),
                "dvar_effect": float(v[names.index("3")] - v[names.index("1")])}

    rows, values, base = [], {}, None
    t_all = time.perf_counter()
    for seg in segs:
        for win in wins:
            t0 = time.perf_counter()
            r = simulate(configs, seeds, welch=WelchOptions(seg, win))
            ok = [r.alive[i] & ~simulated_verdict(r.alive[i], r.env[i], c)["diverged"] for i, c in enumerate(configs)]
            if base is None:  # the two DFT-based versions (they do not depend on the Welch settings)
                em = [ensemble_metric(r.C[i], r.U[i], ok[i], r.C[0], r.U[0], r.alive[0], r.omega)["metric"]
                      for i in range(1, len(names) + 1)]
                mm = [float(np.nanmean(per_record_metric(r.C[i], r.U[i], ok[i], r.C[iB], r.U[iB], r.alive[iB],
                                                          r.omega))) for i in range(1, len(names) + 1)]
                base = {"metric (ensemble)": em, "metric_mean (per record DFT, independent)": mm}
            for p in PAIRINGS:
                ms = [metric_paper_from_result(r, i, 0, iB, pairing=p, alive=ok[i]) for i in range(1, len(names) + 1)]
                v = [m["metric_paper"] for m in ms]
                inside = sum(m["metric_paper_p05"] <= pv <= m["metric_paper_p95"] for m, pv in zip(ms, paper))
                key = (seg, win, p)
                values[key] = ms
                rows.append({"segment_s": seg, "window": win, "pairing": p, **scores(v), "inside_5_95": int(inside),
                             "floor": ms[0]["metric_paper_floor"],
                             "seeds_min": min(m["metric_paper_seeds"] for m in ms)})
            print(f"segment {seg:g} s {win}: {time.perf_counter() - t0:.1f} s; "
                  + "; ".join(f"{x['pairing']} MAE {x['mae']:.3f}" for x in rows[-2:]), flush=True)

    # leave one out: the whole choice (segment, window, pairing) made on nine, the tenth predicted
    keys = list(values)
    V = np.array([[values[k][j]["metric_paper"] for j in range(len(names))] for k in keys])  # (variants, configs)
    loo = []
    for j in range(len(names)):
        rest = [i for i in range(len(names)) if i != j]
        mae_rest = np.abs(V[:, rest] - paper[rest]).mean(axis=1)
        b = int(np.argmin(mae_rest))
        loo.append({"held_out": names[j], "chosen_segment_s": keys[b][0], "chosen_window": keys[b][1],
                    "chosen_pairing": keys[b][2], "in_sample_mae": float(mae_rest[b]), "predicted": float(V[b, j]),
                    "paper": float(paper[j]), "abs_error": float(abs(V[b, j] - paper[j]))})
    oos = float(np.mean([x["abs_error"] for x in loo]))
    default = next(x for x in rows if x["segment_s"] == 10.0 and x["window"] == "hann" and x["pairing"] == "paired") \
        if (10.0 in segs and "hann" in wins) else None
    best = min(rows, key=lambda x: x["mae"])

    def write_csv(path, rs):
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rs[0]))
            w.writeheader()
            w.writerows(rs)

    write_csv(os.path.join(a.out, "estimator_study.csv"), rows)
    write_csv(os.path.join(a.out, "estimator_study_loo.csv"), loo)
    vrows = []
    for (seg, win, p), ms in values.items():
        for n, m, pv in zip(names, ms, paper):
            vrows.append({"segment_s": seg, "window": win, "pairing": p, "config": n, "paper_metric": pv, **m})
    for lab, v in base.items():
        for n, x, pv in zip(names, v, paper):
            vrows.append({"segment_s": "", "window": "", "pairing": lab, "config": n, "paper_metric": pv,
                          "metric_paper": x})
    write_csv(os.path.join(a.out, "estimator_study_values.csv"), vrows)

    f3 = lambda x: f"{x:.3f}"
    md = [f"Estimator study: {S} seeds per configuration, the 10 stable Table 3 configurations "
          f"(`python experiments/estimator_study.py --seeds {S}`).", "",
          "| segment (s) | window | pairing | MAE | Spearman | Pearson | paper inside 5-95% | dvar effect 3-1 | floor |",
          "|---|---|---|---|---|---|---|---|---|"]
    for x in rows:
        md.append(f"| {x['segment_s']:g} | {x['window']} | {x['pairing']} | {f3(x['mae'])} | {x['spearman']:.2f} | "
                  f"{x['pearson']:.2f} | {x['inside_5_95']}/10 | {x['dvar_effect']:+.3f} | {f3(x['floor'])} |")
    for lab, v in base.items():
        s_ = scores(v)
        md.append(f"| - | - | {lab} | {f3(s_['mae'])} | {s_['spearman']:.2f} | {s_['pearson']:.2f} | - | "
                  f"{s_['dvar_effect']:+.3f} | - |")
    md += ["", f"Paper's dvar effect (3 - 1): {PAPER_METRIC['3'] - PAPER_METRIC['1']:+.3f}.", "",
           "Leave one out (the variant with the least MAE on the other nine predicts the tenth):", "",
           "| held out | chosen segment (s) | window | pairing | in-sample MAE | predicted | paper | error |",
           "|---|---|---|---|---|---|---|---|"]
    for x in loo:
        md.append(f"| {x['held_out']} | {x['chosen_segment_s']:g} | {x['chosen_window']} | {x['chosen_pairing']} | "
                  f"{f3(x['in_sample_mae'])} | {f3(x['predicted'])} | {x['paper']:.2f} | {f3(x['abs_error'])} |")
    md += ["", f"Out-of-sample MAE: {oos:.3f}.  Best in-sample variant: {best['segment_s']:g} s {best['window']} "
               f"{best['pairing']} (MAE {best['mae']:.3f})."]
    if default:
        md.append(f"Default (10 s Hann paired): MAE {default['mae']:.3f}, Spearman {default['spearman']:.2f}, "
                  f"Pearson {default['pearson']:.2f}, {default['inside_5_95']}/10 inside the 5-95% band.")
    md.append(f"Total time {time.perf_counter() - t_all:.0f} s.")
    with open(os.path.join(a.out, "estimator_study.md"), "w") as f:
        f.write("\n".join(md) + "\n")
    print("\n".join(md))
    print(json.dumps({"oos_mae": oos, "best": best, "default": default}))


if __name__ == "__main__":
    main()

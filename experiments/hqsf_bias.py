"""Bias of the closed-loop ensemble HQSF estimate (SPEC 8), measured.

c(t) is made inside the loop from noisy cues, so the H1 estimate |sum conj(C) U| / sum |C|^2
is biased like any closed-loop estimate.  This script measures the bias as the Eq. 9 area
between the noisy nominal ensemble H1 and the noise-free nominal H1 (holds kept), for
several dvar and seed counts, and shows how per-record jaggedness grows with dvar while
the ensemble barely moves.

    python experiments/hqsf_bias.py --seeds 128
"""

import argparse
import json

import numpy as np

from jaxfid.config import table3_config
from jaxfid.estimate.hqsf import ensemble_hqsf, per_record_hqsf
from jaxfid.estimate.metric import axis_metric, fidelity_metric
from jaxfid.studies.engine import simulate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=128)
    ap.add_argument("--out", default=None, help="write the numbers as JSON here")
    a = ap.parse_args()
    dvars = (0.0, 0.1, 0.25)
    cfgs = [table3_config("nominal", dvar=(d,) * 5, noise=d > 0, name=f"dvar={d}") for d in dvars]
    r = simulate(cfgs, np.arange(a.seeds))
    om = r.omega
    H_free = ensemble_hqsf(r.C[0], r.U[0], axis=0)
    out = {}
    for i, d in enumerate(dvars):
        H = ensemble_hqsf(r.C[i], r.U[i], axis=0)
        pr = per_record_hqsf(r.C[i], r.U[i])
        jag = fidelity_metric(pr, H_free[None], om)
        out[str(d)] = {
            "ensemble_bias_roll": float(axis_metric(H[0], H_free[0], om)),
            "ensemble_bias_heave": float(axis_metric(H[1], H_free[1], om)),
            "ensemble_bias_metric": float(fidelity_metric(H, H_free, om)),
            "per_record_vs_noise_free_mean": float(np.mean(jag)),
        }
        print(f"dvar {d}: ensemble H1 vs noise-free H1: roll {out[str(d)]['ensemble_bias_roll']:.3f}, "
              f"heave {out[str(d)]['ensemble_bias_heave']:.3f}, metric {out[str(d)]['ensemble_bias_metric']:.3f}; "
              f"per-record metric vs noise-free, mean over seeds {out[str(d)]['per_record_vs_noise_free_mean']:.3f}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"seeds": a.seeds, "results": out}, f, indent=1)


if __name__ == "__main__":
    main()

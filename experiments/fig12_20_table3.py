"""Figs. 12-20 of the rotorcraft example (headless).

    python experiments/fig12_20_table3.py --seeds 128 --out figures

Runs the Table 3 job (jaxfid.studies.table3.run_table3) and the nominal records, then writes
fig12..fig20 PNGs into --out (Agg backend, no display needed).
"""

import argparse
import os

os.environ.setdefault("MPLBACKEND", "Agg")

from jaxfid.plots.figures import nominal_records, table3_figures  # noqa: E402
from jaxfid.studies.table3 import DEFAULT_SEEDS, run_table3  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=DEFAULT_SEEDS)
    ap.add_argument("--out", default="figures")
    a = ap.parse_args()
    res = run_table3(a.seeds)
    for p in table3_figures(res, nominal_records(), a.out):
        print(f"wrote {p}")


if __name__ == "__main__":
    main()

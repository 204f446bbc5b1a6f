"""Figs. 12-20 of the rotorcraft example (headless).

    python experiments/fig12_20_table3.py --seeds 128 --out figures

Runs the Table 3 study (resumable in --results) and the nominal records, then draws
fig12..fig20 PNGs into --out from the result files (Agg backend, no display needed).
"""

import argparse

from jaxfid.plots.table3 import table3_figures
from jaxfid.studies.table3 import DEFAULT_SEEDS, nominal_records, reproduce, write_nominal_records


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=DEFAULT_SEEDS)
    ap.add_argument("--out", default="figures")
    ap.add_argument("--results", default="results/table3")
    a = ap.parse_args()
    reproduce(a.results, a.seeds)
    write_nominal_records(nominal_records(), a.results)
    for p in table3_figures(a.results, a.out):
        print(f"wrote {p}")


if __name__ == "__main__":
    main()

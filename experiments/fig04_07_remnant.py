"""Figures 4-7 (visual-cue remnant study) of Hess & Siwakosit (2001), headless.

    python experiments/fig04_07_remnant.py --out figures/ --seeds 16

Computes the figures' data (simulations and calibrations) into --results, then draws
them from those files.
"""

import argparse

from jaxfid.plots.remnant import remnant_figures
from jaxfid.studies.remnant_figures import remnant_figure_data


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="figures/", help="output directory (default figures/)")
    ap.add_argument("--results", default="results/remnant_figures", help="where the figures' data go")
    ap.add_argument("--seeds", type=int, default=16, help="seeds averaged per PSD (default 16)")
    ap.add_argument("--quick", action="store_true", help="short records, no calibration (CI)")
    args = ap.parse_args(argv)
    remnant_figure_data(args.results, seeds=args.seeds, quick=args.quick)
    for p in remnant_figures(args.results, args.out):
        print(p)


if __name__ == "__main__":
    main()

"""Figures 4-7 (visual-cue remnant study) of Hess & Siwakosit (2001), headless.

    python experiments/fig04_07_remnant.py --out figures/ --seeds 16
"""

import argparse

from jaxfid.plots.remnant_figures import make_figures


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="figures/", help="output directory (default figures/)")
    ap.add_argument("--seeds", type=int, default=16, help="seeds averaged per PSD (default 16)")
    ap.add_argument("--quick", action="store_true", help="short records, no calibration (CI)")
    args = ap.parse_args(argv)
    for p in make_figures(args.out, seeds=args.seeds, quick=args.quick):
        print(p)


if __name__ == "__main__":
    main()
